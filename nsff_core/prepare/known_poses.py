"""Captures that come with their cameras: nerfstudio `transforms.json` or LLFF `poses_bounds.npy`."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nsff_core.cameras import Intrinsics
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.frames import IMAGE_EXTENSIONS, Frame, FrameSelection, list_images, read_image_folder

STAGE = "poses"


@dataclass
class PosedCapture:
    """Frames with known cameras. c2w: OpenGL camera-to-world [4, 4] per frame; intrinsics at working size."""

    frames: list[Frame]
    c2w: list[np.ndarray]
    intrinsics: list[Intrinsics]
    times: list[float] | None  # normalised [0, 1] when the input gave them
    distortion: list[np.ndarray | None]  # OpenCV (k1, k2, p1, p2) per frame, None when absent
    bounds: np.ndarray | None = None  # [N, 2] near/far when the input gave them
    info: dict = field(default_factory=dict)


def _mismatch(cause: str, hint: str = "fix transforms.json so each frame names an existing image of the stated size"):
    return PrepareError(STAGE, "transforms_mismatch", cause, hint)


def _resolve_image(root: Path, file_path: str) -> Path:
    p = (root / file_path).resolve()
    if not p.is_relative_to(root.resolve()):  # an uploaded capture must not read the server's other files
        raise _mismatch(f"frame file_path '{file_path}' points outside the capture folder",
                        "give file_path relative to transforms.json, inside its folder (e.g. images/0001.png)")
    if p.is_file():
        return p
    for ext in IMAGE_EXTENSIONS:  # Blender-style file paths omit the extension
        q = p.with_name(p.name + ext)
        if q.is_file():
            return q
    raise _mismatch(f"frame file_path '{file_path}' does not exist in the capture folder {root.name}/")


def _intrinsics_of(d: dict, fallback: dict, w: int, h: int) -> Intrinsics:
    g = {**fallback, **d}
    if "fl_x" not in g and "camera_angle_x" in g:
        g["fl_x"] = 0.5 * w / math.tan(0.5 * float(g["camera_angle_x"]))
    if "fl_x" not in g:
        raise _mismatch("no focal length: neither fl_x nor camera_angle_x is given",
                        "add fl_x (and fl_y, cx, cy) globally or per frame")
    fx = float(g["fl_x"])
    return Intrinsics(fx, float(g.get("fl_y", fx)), float(g.get("cx", w / 2)), float(g.get("cy", h / 2)), w, h)


def read_transforms(folder: str | Path, sel: FrameSelection = FrameSelection()) -> PosedCapture:
    """A nerfstudio-style capture: camera_to_world in OpenGL axes, intrinsics global or per frame."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "transforms.json").read_text())
    except json.JSONDecodeError as e:
        raise _mismatch(f"transforms.json is not valid JSON ({e})", "fix the JSON syntax") from e
    entries = meta.get("frames")
    if not isinstance(entries, list) or not entries:
        raise _mismatch("transforms.json has no 'frames' list", "list the frames with file_path and transform_matrix")
    for k, fr in enumerate(entries):
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise _mismatch(f"frame {k} lacks file_path or transform_matrix")
        m = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise _mismatch(f"frame {k} transform_matrix is not a finite 4x4 matrix")
    has_time = all("time" in fr for fr in entries)
    if has_time:
        entries = sorted(entries, key=lambda fr: float(fr["time"]))
    files = [_resolve_image(folder, fr["file_path"]) for fr in entries]
    frames, info = read_image_folder(folder, sel, files=files)
    kept = [entries[f.source_index] for f in frames]
    src_w, src_h = info["source_size"]
    w, h = info["working_size"]
    intrinsics, distortion = [], []
    for fr in kept:
        fw, fh = int(fr.get("w", meta.get("w", src_w))), int(fr.get("h", meta.get("h", src_h)))
        if (fw, fh) != (src_w, src_h):
            raise _mismatch(f"transforms.json says {fw}x{fh} for {fr['file_path']}, the image is {src_w}x{src_h}")
        intrinsics.append(_intrinsics_of(fr, meta, src_w, src_h).scaled(w, h))
        k = [float(fr.get(n, meta.get(n, 0.0))) for n in ("k1", "k2", "p1", "p2")]
        distortion.append(np.array(k) if any(k) else None)
    for f, fr in zip(frames, kept):
        f.source_name = fr["file_path"]
    times = [float(fr["time"]) for fr in kept] if has_time else None
    if times is not None and not all(0.0 <= t <= 1.0 for t in times):
        raise _mismatch("frame times must lie in [0, 1]", "normalise 'time' over the clip to [0, 1]")
    info.update(kind="transforms.json", path=str(folder))
    return PosedCapture(frames, [np.asarray(fr["transform_matrix"], dtype=np.float64) for fr in kept],
                        intrinsics, times, distortion, None, info)


def llff_to_opengl(poses_bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """poses_bounds [N, 17] -> (c2w [N, 4, 4] OpenGL, hwf [N, 3] at full resolution, bounds [N, 2]).

    LLFF stores 3x5 matrices whose rotation columns are the camera's (down, right, back) axes.
    """
    p = poses_bounds[:, :15].reshape(-1, 3, 5)
    c2w = np.tile(np.eye(4), (len(p), 1, 1))
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = p[:, :, 1], -p[:, :, 0], p[:, :, 2], p[:, :, 3]
    return c2w, p[:, :, 4], poses_bounds[:, 15:17]


def read_llff(folder: str | Path, sel: FrameSelection = FrameSelection()) -> PosedCapture:
    """An LLFF capture: poses_bounds.npy beside images/ (or images_2/4/8, whichever holds one image per pose)."""
    folder = Path(folder)
    try:
        pb = np.load(folder / "poses_bounds.npy")
    except Exception as e:
        raise _mismatch(f"poses_bounds.npy cannot be read ({e})", "write it as numpy array [N, 17]") from e
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise _mismatch(f"poses_bounds.npy has shape {pb.shape}, expected [N, 17]", "write it as [N, 17]")
    c2w, hwf, bounds = llff_to_opengl(pb)
    candidates = [d for d in sorted(folder.glob("images*")) if d.is_dir() and len(list_images(d)) == len(pb)]
    if not candidates:
        found = {d.name: len(list_images(d)) for d in folder.glob("images*") if d.is_dir()}
        raise _mismatch(f"poses_bounds.npy has {len(pb)} poses but no images folder holds that many "
                        f"(found {found or 'no images folder'})", "keep one image per pose in images/")
    # The smallest folder that still reaches the working height; else the largest.
    sizes = {d: read_image_folder(d, FrameSelection(max_frames=1, height=None))[1]["source_size"] for d in candidates}
    tall = [d for d in candidates if sel.height is None or sizes[d][1] >= sel.height]
    chosen = min(tall, key=lambda d: sizes[d][1]) if tall else max(candidates, key=lambda d: sizes[d][1])
    frames, info = read_image_folder(chosen, sel)
    src_w, src_h = info["source_size"]
    w, h = info["working_size"]
    idx = [f.source_index for f in frames]
    intrinsics = []
    for i in idx:
        full_h, full_w, focal = hwf[i]
        if abs(full_w / full_h - src_w / src_h) > 0.02:
            raise _mismatch(f"poses_bounds.npy says {full_w:.0f}x{full_h:.0f}, images in {chosen.name} are "
                            f"{src_w}x{src_h} (another aspect ratio)", "use the images the poses were made for")
        f = focal * src_w / full_w
        intrinsics.append(Intrinsics(f, f, src_w / 2, src_h / 2, src_w, src_h).scaled(w, h))
    info.update(kind="llff", path=str(folder), images_folder=chosen.name)
    n = len(pb)
    return PosedCapture(frames, [c2w[i] for i in idx], intrinsics, [i / max(n - 1, 1) for i in idx],
                        [None] * len(idx), bounds[idx], info)
