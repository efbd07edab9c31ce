"""Images, masks and videos: RGB PNG read/write, masks read, written and grown, H.264 mp4 writing
(browser-playable)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np


def to_uint8(img: np.ndarray) -> np.ndarray:
    """Float [H, W, 3] in [0, 1] -> uint8 (uint8 passes through)."""
    if img.dtype == np.uint8:
        return img
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def write_rgb(path: str | Path, img: np.ndarray) -> None:
    """Write an RGB image [H, W, 3] (uint8, or float in [0, 1]) as PNG/JPEG by extension."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(to_uint8(img), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write image {path}")


def read_rgb(path: str | Path) -> np.ndarray:
    """RGB uint8 [H, W, 3]; raises ValueError for a file that is not a readable image."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path} is not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Bool mask [H, W] -> 8-bit PNG (255 = True)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), mask.astype(np.uint8) * 255)


def read_mask(path: str | Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ValueError(f"{path} is not a readable mask image")
    return m > 127


def grow_mask(mask: np.ndarray, px: int) -> np.ndarray:
    """Grow a mask [H, W] by `px` pixels (a disc of radius px, so no square corners): bool [H, W]."""
    if px <= 0:
        return mask.astype(bool)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), disc).astype(bool)


def static_weight(moving: np.ndarray, dilate_px: int) -> np.ndarray:
    """The weight a static point may take its colour from a frame with motion mask moving [H, W] (bool): 0 inside
    the mask grown by dilate_px, fading to 1 over a 3 px box outside it (no seam) -> float32 [H, W]."""
    return 1.0 - cv2.blur(grow_mask(moving, dilate_px).astype(np.float32), (3, 3))


def write_mp4(path: str | Path, frames: Iterable[np.ndarray], fps: float, crf: int = 18) -> Path:
    """Encode RGB frames (all the same even size) as H.264 yuv420p with +faststart, via imageio-ffmpeg.

    Written to a temporary name and renamed, so a reader never sees a half-written file.
    """
    import imageio_ffmpeg  # here, not at the top: the frames' code runs where no ffmpeg is installed
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    writer = None
    try:
        for f in frames:
            f = to_uint8(f)
            if writer is None:
                h, w = f.shape[:2]
                if h % 2 or w % 2:
                    raise ValueError(f"H.264 yuv420p needs even frame sizes, got {w}x{h}")
                writer = imageio_ffmpeg.write_frames(
                    str(tmp), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p", quality=None,
                    macro_block_size=2, output_params=["-crf", str(crf), "-movflags", "+faststart"],
                )
                writer.send(None)
            writer.send(np.ascontiguousarray(f))
        if writer is None:
            raise ValueError("no frames to encode")
        writer.close()
        os.replace(tmp, path)
    finally:
        if writer is not None:  # a frame that failed mid-way: stop ffmpeg too (a no-op after the close above)
            writer.close()
        if tmp.exists():
            tmp.unlink()
    return path
