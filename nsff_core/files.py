"""Atomic file writes: a reader (or a crash) never leaves a half-written JSON or array behind."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np


def partial_folder(parent: Path, name: str) -> Path:
    """An empty folder in `parent` to write the folder `name` into before `replace_folder` puts it in place (this
    process's own: one left by a crash of it is cleared)."""
    tmp = parent / f".{name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def replace_folder(tmp: Path, final: Path) -> Path:
    """Put the finished folder `tmp` at `final`, replacing an older one whole (moved aside, then removed): a reader
    sees the old set or the new one, never half of each."""
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def _replace_from_tmp(path: Path, write) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_json(path: str | Path, obj) -> Path:
    def write(tmp: Path):
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")

    return _replace_from_tmp(Path(path), write)


def read_json(path: str | Path):
    return json.loads(Path(path).read_text())


def write_npz(path: str | Path, **arrays) -> Path:
    def write(tmp: Path):
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    return _replace_from_tmp(Path(path), write)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY point cloud: xyz [N, 3] float32, rgb [N, 3] uint8 (grey when None)."""
    xyz = np.asarray(xyz, dtype="<f4").reshape(-1, 3)
    rgb = np.full((len(xyz), 3), 200, np.uint8) if rgb is None else np.asarray(rgb, np.uint8).reshape(-1, 3)
    rec = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["red"], rec["green"], rec["blue"] = rgb.T
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(xyz)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")

    def write(tmp: Path):
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(rec.tobytes())

    return _replace_from_tmp(Path(path), write)


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by write_ply: (xyz [N, 3] float32, rgb [N, 3] uint8)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(next(line.split()[-1] for line in data[:end].decode().splitlines() if line.startswith("element vertex")))
    rec = np.frombuffer(data[end:], dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)], count=n)
    return rec["xyz"].copy(), rec["rgb"].copy()
