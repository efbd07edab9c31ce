"""Atomic file writes: a reader (or a crash) never leaves a half-written JSON or array behind."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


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
