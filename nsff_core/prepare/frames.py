"""Frames from a video file or a folder of images: exact consecutive frames with source index and time."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.options import FRAMES_STAGE as STAGE
from nsff_core.prepare.options import FrameSelection

VIDEO_EXTENSIONS = {".mp4", ".mov", ".avi", ".webm", ".mkv", ".m4v"}
IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


# the frames at the clip's own size are kept (for textured renders above the working size) while they take at
# most this much memory together; a longer or larger clip keeps the working size only, and the report says so
FULL_SIZE_BUDGET_BYTES = 2 * 1024**3


@dataclass
class Frame:
    """One input frame: its index in the source, its time in seconds, the RGB image [H, W, 3] uint8 at the working
    size, and `full`, the same frame at the source's size where that is larger (None where it is not, or where
    the clip's frames at its size would not fit `FULL_SIZE_BUDGET_BYTES`)."""

    source_index: int
    timestamp: float
    image: np.ndarray
    source_name: str = ""
    full: np.ndarray | None = None


class _FullSize:
    """Keeps each frame at the source size while the total stays within the budget; past it, none."""

    def __init__(self, source: tuple[int, int], working: tuple[int, int]):
        self.on = source[0] * source[1] > working[0] * working[1]
        self.used = 0

    def keep(self, img: np.ndarray, frames: list[Frame]) -> np.ndarray | None:
        if not self.on:
            return None
        self.used += img.nbytes
        if self.used > FULL_SIZE_BUDGET_BYTES:
            self.on = False
            for f in frames:
                f.full = None
            return None
        return img

    def info(self) -> dict:
        return {"full_size_kept": self.on}


def working_size(width: int, height: int, target_height: int | None) -> tuple[int, int]:
    """(w, h) at the target height, never upscaled, both even (H.264 and the 2x2 pyramid need it)."""
    if target_height is None or target_height >= height:
        w, h = width, height
    else:
        w, h = width * target_height / height, target_height
    return max(2, int(round(w / 2)) * 2), max(2, int(round(h / 2)) * 2)


def resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (img.shape[1], img.shape[0]) == size:
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def _looks_like_video(path: Path) -> bool:
    """Container signatures: ISO-BMFF (mp4/mov), RIFF AVI, EBML (webm/mkv)."""
    head = path.read_bytes()[:12] if path.stat().st_size else b""
    return head[4:8] == b"ftyp" or head[:4] == b"RIFF" or head[:4] == b"\x1a\x45\xdf\xa3"


def _keep(ts: float, sel: FrameSelection, last_kept: float | None) -> bool:
    if sel.start is not None and ts < sel.start - 1e-6:
        return False
    if sel.end is not None and ts > sel.end + 1e-6:
        return False
    # Subsample to the target rate: keep a frame once a full period has passed since the last one kept.
    return sel.fps is None or last_kept is None or ts - last_kept >= 1.0 / sel.fps - 1e-3


def _stride(sel: FrameSelection, declared: int, fps: float) -> int:
    """--max-frames (or, without it, the target frame count) without --fps spreads the frames over the whole
    range at a uniform rate (every k-th frame): the baseline, hence the parallax COLMAP needs, then spans the
    clip rather than its first second."""
    if sel.fps is not None or (sel.max_frames is None and sel.target_frames is None) or declared <= 0:
        return 1
    first = int(sel.start * fps) if sel.start and fps else 0
    last = min(declared, int(sel.end * fps) + 1) if sel.end is not None and fps else declared
    if sel.max_frames is not None:
        return max(1, math.ceil((last - first) / sel.max_frames))
    return max(1, round((last - first) / sel.target_frames))


def read_video(path: str | Path, sel: FrameSelection = FrameSelection()) -> tuple[list[Frame], dict]:
    """Decode every frame in order, keep the selected ones. Returns (frames, info about the source)."""
    path = Path(path)
    sel.validate()
    if not path.is_file():
        raise PrepareError(STAGE, "input_missing", f"{path} does not exist", "check the path of the clip")
    if path.stat().st_size == 0:
        raise PrepareError(STAGE, "empty_file", f"{path.name} is empty (0 bytes)", "upload the complete clip")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        if _looks_like_video(path):
            raise PrepareError(STAGE, "unreadable_video", f"{path.name} looks like a video but cannot be decoded: "
                               "it is truncated or corrupt", "upload the complete file, or re-export it as H.264 mp4")
        raise PrepareError(STAGE, "not_a_video", f"{path.name} is not a video file OpenCV/ffmpeg can read",
                           "upload an mp4, mov, avi or webm clip")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    src_w, src_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    size = working_size(src_w, src_h, sel.height)
    stride = _stride(sel, declared, fps)
    full = _FullSize((src_w, src_h), size)
    frames: list[Frame] = []
    decoded, in_range, last_kept = 0, 0, None
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        ms = cap.get(cv2.CAP_PROP_POS_MSEC)
        ts = ms / 1000.0 if ms > 0 or decoded == 0 else decoded / fps if fps else float(decoded)
        if _keep(ts, sel, last_kept):
            if in_range % stride == 0:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                frames.append(Frame(decoded, ts, resize(rgb, size), full=full.keep(rgb, frames)))
                last_kept = ts
                if sel.max_frames is not None and len(frames) >= sel.max_frames:
                    break
            in_range += 1
        decoded += 1
    cap.release()
    stopped_early = sel.max_frames is not None and len(frames) >= sel.max_frames
    if decoded == 0 and not frames:
        raise PrepareError(STAGE, "unreadable_video", f"{path.name} opened but no frame could be decoded",
                           "the file is truncated or corrupt: upload the complete file")
    if not stopped_early and sel.end is None and declared and decoded < 0.9 * declared:
        raise PrepareError(STAGE, "truncated_video", f"{path.name} declares {declared} frames but only {decoded} "
                           "could be decoded: the file is truncated", "upload the complete file")
    info = {"kind": "video", "path": str(path), "fps": fps, "declared_frames": declared, "decoded_frames": decoded,
            "in_range": in_range, "stride": stride,
            "source_size": [src_w, src_h], "working_size": list(size), **full.info()}
    return frames, info


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")),
                  key=lambda p: _natural_key(p.name))


def read_image_folder(folder: str | Path, sel: FrameSelection = FrameSelection(),
                      files: list[Path] | None = None) -> tuple[list[Frame], dict]:
    """Images in natural name order (or the given `files`); time = index / fps (30 when no --fps)."""
    folder = Path(folder)
    sel.validate()
    files = list_images(folder) if files is None else files
    if not files:
        raise PrepareError(STAGE, "no_images", f"{folder} holds no images ({', '.join(sorted(IMAGE_EXTENSIONS))})",
                           "point at a folder of frames, a video file, or a folder with transforms.json")
    rate = sel.fps or 30.0
    stride = _stride(replace(sel, fps=None), len(files), rate)  # here fps only times the frames
    frames, size, in_range = [], None, 0
    for i, f in enumerate(files):
        ts = i / rate
        if (sel.start is not None and ts < sel.start) or (sel.end is not None and ts > sel.end):
            continue
        in_range += 1
        if (in_range - 1) % stride:
            continue
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise PrepareError(STAGE, "unreadable_image", f"{f.name} is not a readable image",
                               "remove or replace the file")
        if size is None:
            src_h, src_w = img.shape[:2]
            size = working_size(src_w, src_h, sel.height)
            full = _FullSize((src_w, src_h), size)
        elif (img.shape[1], img.shape[0]) != (src_w, src_h):
            raise PrepareError(STAGE, "mixed_sizes", f"{f.name} is {img.shape[1]}x{img.shape[0]}, the first image "
                               f"is {src_w}x{src_h}", "all frames of one capture must have the same size")
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        frames.append(Frame(i, ts, resize(rgb, size), f.name, full.keep(rgb, frames)))
        if sel.max_frames is not None and len(frames) >= sel.max_frames:
            break
    if not frames:
        raise PrepareError(STAGE, "too_few_frames", "no image falls inside --start/--end", "widen the time range")
    info = {"kind": "images", "path": str(folder), "fps": rate, "timestamps_assumed": sel.fps is None,
            "source_size": [src_w, src_h], "working_size": list(size), "in_range": in_range, "stride": stride,
            **full.info()}
    return frames, info
