"""A multi-camera capture made from real photos: LLFF fern's 20 frames and reference poses, each frame taken
by one of three "cameras" that crop and zoom it differently (another focal length and principal point, one
image size), cycling as a rig's cameras do. Geometry stays exact: a crop and resize is a change of intrinsics.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from nsff_core.images import read_rgb, write_rgb
from nsff_core.prepare.known_poses import llff_to_opengl

# (share of the image a camera keeps, shift of its window's centre as a share of the width and height)
RIG = ((1.0, 0.0, 0.0), (0.8, 0.08, -0.05), (0.65, -0.1, 0.08))


def zoom(img: np.ndarray, keep: float, shift_x: float, shift_y: float, width: int, height: int
         ) -> tuple[np.ndarray, np.ndarray]:
    """The window of `img` [H, W, 3] keeping `keep` of each side, its centre shifted, resized to width x height:
    (image [height, width, 3], the affine pixel map [3, 3] from img's pixels to the new image's, centres at +0.5)."""
    h0, w0 = img.shape[:2]
    x0 = (1 - keep) / 2 * w0 + shift_x * w0
    y0 = (1 - keep) / 2 * h0 + shift_y * h0
    sx, sy = width / (keep * w0), height / (keep * h0)
    A = np.array([[sx, 0, -x0 * sx], [0, sy, -y0 * sy], [0, 0, 1]])
    M = A[:2].copy()
    M[:, 2] += 0.5 * np.array([sx, sy]) - 0.5  # OpenCV's pixel centres sit at integers
    return cv2.warpAffine(img, M, (width, height), flags=cv2.INTER_AREA), A


def fern_rig(fern: Path, out: Path, width: int = 168, height: int = 126, rig=RIG) -> Path:
    """Write the rig capture (transforms.json with per-frame intrinsics, images/) to `out`; returns `out`."""
    pb = np.load(fern / "poses_bounds.npy")
    c2w, hwf, _ = llff_to_opengl(pb)
    files = sorted((fern / "images_8").iterdir())
    (out / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for k, f in enumerate(files):
        img = read_rgb(f)
        h0, w0 = img.shape[:2]
        focal = hwf[k, 2] * w0 / hwf[k, 1]
        im, A = zoom(img, *rig[k % len(rig)], width, height)
        K = A @ np.array([[focal, 0, w0 / 2], [0, focal, h0 / 2], [0, 0, 1]])
        write_rgb(out / "images" / f"{k:03d}.png", im)
        frames.append({"file_path": f"images/{k:03d}.png", "transform_matrix": c2w[k].tolist(),
                       "time": k / (len(files) - 1), "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2],
                       "cy": K[1, 2], "w": width, "h": height})
    (out / "transforms.json").write_text(json.dumps({"camera_model": "PINHOLE", "frames": frames}, indent=1))
    return out
