"""Artifact storage: one folder per scene and per render under a storage root (a local directory, or any
mounted volume shared by the API and the workers). Every file lands by temp file + rename."""
from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path


class Storage:
    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    # -- layout --------------------------------------------------------------------------------------------
    def scene_dir(self, scene_id: str) -> Path:
        return self.root / "scenes" / scene_id

    def upload_dir(self, scene_id: str) -> Path:
        """What the user sent, kept as sent: a clip, or a frames-plus-poses archive."""
        return self.scene_dir(scene_id) / "upload"

    def prepared_dir(self, scene_id: str) -> Path:
        return self.scene_dir(scene_id) / "scene"

    def run_dir(self, scene_id: str) -> Path:
        return self.scene_dir(scene_id) / "run"

    def render_dir(self, render_id: str) -> Path:
        return self.root / "renders" / render_id

    def tmp_dir(self) -> Path:
        d = self.root / "tmp"
        d.mkdir(parents=True, exist_ok=True)
        return d

    # -- writes --------------------------------------------------------------------------------------------
    def temp_path(self, suffix: str = "") -> Path:
        """A fresh path in the storage's own tmp folder (same filesystem, so a rename is atomic)."""
        return self.tmp_dir() / f"{uuid.uuid4().hex}{suffix}"

    @staticmethod
    def commit(tmp: Path, final: Path) -> Path:
        """Move a finished temp file into place; refuses to replace an existing artifact."""
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            raise FileExistsError(f"{final} already exists; artifacts are never overwritten")
        os.replace(tmp, final)
        return final

    @staticmethod
    def write_bytes(final: Path, data: bytes) -> Path:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex}.tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        return final

    def sweep_tmp(self, older_than_s: float = 86400) -> int:
        """Remove temp files a crashed process left (an upload cut off by an API restart)."""
        n, cutoff = 0, time.time() - older_than_s
        for p in self.tmp_dir().iterdir():
            if p.is_file() and p.stat().st_mtime < cutoff:
                p.unlink(missing_ok=True)
                n += 1
        return n

    def delete_scene(self, scene_id: str) -> None:
        shutil.rmtree(self.scene_dir(scene_id), ignore_errors=True)

    def delete_render(self, render_id: str) -> None:
        shutil.rmtree(self.render_dir(render_id), ignore_errors=True)
