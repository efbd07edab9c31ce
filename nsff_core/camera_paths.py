"""Camera paths for rendering: nerfstudio's camera-path JSON, its validation, and a scene's captured cameras.

A camera path is one camera per output frame: an OpenGL camera-to-world (the scene's world frame, as in
`transforms.json`), a vertical field of view and a render time in [0, 1]. The JSON is nerfstudio's
(`ns-render camera-path` / the viewer's "export path"):

    {"camera_type": "perspective", "render_width": W, "render_height": H, "fps": 30, "seconds": 2,
     "camera_path": [{"camera_to_world": [16 floats, row-major 4x4], "fov": 50.0, "aspect": W / H,
                      "render_time": 0.5}, ...]}

The preset shots made from a scene's own cameras are in `shots.py`.
"""
from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nsff_core.cameras import Intrinsics, view_camera
from nsff_core.files import read_json, write_json

MAX_RENDER_SIZE = 4096
# a shot's frame rate: below one frame a second it is a slide show (and 1e-308 made the encoder fail), beyond 240
# a 'seconds' figure means nothing to a player
MIN_FPS, MAX_FPS = 1.0, 240.0
ORTHONORMAL_TOL = 1e-3
ASPECT_TOL = 0.01


class CameraPathError(ValueError):
    """A camera path that cannot be rendered; `field` names the offending JSON entry ("" for the whole file)."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)


@dataclass(frozen=True, eq=False)
class CameraPath:
    """F render cameras: c2w [F, 4, 4] (OpenGL, scene world frame), fov_deg [F] (vertical), times [F] in [0, 1]."""

    width: int
    height: int
    fps: float
    c2w: np.ndarray
    fov_deg: np.ndarray
    times: np.ndarray

    def __post_init__(self):
        c2w = np.array(self.c2w, dtype=np.float64)
        fov = np.array(self.fov_deg, dtype=np.float64).reshape(-1)
        times = np.array(self.times, dtype=np.float64).reshape(-1)
        if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(c2w) == 0:
            raise ValueError(f"c2w must be [F, 4, 4] with F >= 1, got {c2w.shape}")
        if fov.shape != (len(c2w),) or times.shape != (len(c2w),):
            raise ValueError(f"fov_deg {fov.shape} and times {times.shape} must both be [{len(c2w)}]")
        if int(self.width) < 1 or int(self.height) < 1 or not MIN_FPS <= float(self.fps) <= MAX_FPS:
            raise ValueError(f"need a positive size and {MIN_FPS:g} to {MAX_FPS:g} fps, got {self.width}x"
                             f"{self.height} at {self.fps} fps")
        for a in (c2w, fov, times):
            a.setflags(write=False)  # frozen means frozen: no one edits a path in place behind its owner's back
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "fps", float(self.fps))
        object.__setattr__(self, "c2w", c2w)
        object.__setattr__(self, "fov_deg", fov)
        object.__setattr__(self, "times", times)

    def __len__(self) -> int:
        return len(self.c2w)

    def __eq__(self, other) -> bool:
        if not isinstance(other, CameraPath):
            return NotImplemented
        return ((self.width, self.height, self.fps) == (other.width, other.height, other.fps)
                and all(np.array_equal(a, b) for a, b in
                        ((self.c2w, other.c2w), (self.fov_deg, other.fov_deg), (self.times, other.times))))

    def intrinsics(self, i: int) -> Intrinsics:
        """Frame i's pinhole camera, nerfstudio's convention: square pixels, principal point at the image centre."""
        f = 0.5 * self.height / math.tan(math.radians(float(self.fov_deg[i])) / 2)
        return Intrinsics(f, f, self.width / 2, self.height / 2, self.width, self.height)

    def to_json(self) -> dict:
        """nerfstudio camera-path dict (plain Python types, ready for json.dumps)."""
        aspect = self.width / self.height
        return {
            "camera_type": "perspective",
            "render_width": self.width,
            "render_height": self.height,
            "fps": self.fps,
            "seconds": len(self) / self.fps,
            "camera_path": [
                {"camera_to_world": [float(v) for v in m.reshape(-1)], "fov": float(fov), "aspect": aspect,
                 "render_time": float(t)}
                for m, fov, t in zip(self.c2w, self.fov_deg, self.times)
            ],
        }


# ---------------------------------------------------------------------------------------------- parsing


def _is_number(x) -> bool:
    # bool is an int subclass in Python, and `"fps": true` is a mistake, not 1 frame per second; JSON integers
    # are unbounded, and one too big for a float is not a usable number either
    if not isinstance(x, numbers.Real) or isinstance(x, (bool, np.bool_)):
        return False
    try:
        float(x)
    except OverflowError:
        return False
    return True


def _finite(d: dict, key: str, field: str, hint: str) -> float:
    if key not in d:
        raise CameraPathError(field, f"missing; {hint}")
    x = d[key]
    if not _is_number(x) or not math.isfinite(float(x)):
        raise CameraPathError(field, f"must be a finite number, got {x!r}; {hint}")
    return float(x)


def _size(d: dict, key: str) -> int:
    hint = f"give the output size in pixels as an even integer in 2..{MAX_RENDER_SIZE}"
    x = d.get(key)
    if key not in d:
        raise CameraPathError(key, f"missing; {hint}")
    if not _is_number(x) or not math.isfinite(float(x)) or float(x) != int(x):
        raise CameraPathError(key, f"must be an integer, got {x!r}; {hint}")
    if not 1 <= int(x) <= MAX_RENDER_SIZE:
        raise CameraPathError(key, f"{int(x)} is out of range; {hint}")
    if int(x) % 2:  # H.264 yuv420p stores colour at half resolution: the mp4 needs even sizes
        raise CameraPathError(key, f"{int(x)} is odd; the H.264 video needs even sizes: use {int(x) + 1}")
    return int(x)


def _matrix(x, field: str) -> np.ndarray:
    """camera_to_world as 16 numbers (row-major, as nerfstudio writes it) or a 4x4 nested list -> [4, 4]."""
    hint = "give camera_to_world as 16 numbers (a row-major 4x4 camera-to-world) or a 4x4 list of rows"
    if not isinstance(x, (list, tuple)):
        raise CameraPathError(field, f"must be a list, got {type(x).__name__}; {hint}")
    if len(x) == 4 and all(isinstance(r, (list, tuple)) for r in x):
        if any(len(r) != 4 for r in x):
            raise CameraPathError(field, f"rows must have 4 numbers, got lengths {[len(r) for r in x]}; {hint}")
        flat = [v for r in x for v in r]
    elif len(x) == 16:
        flat = list(x)
    else:
        raise CameraPathError(field, f"has {len(x)} entries; {hint}")
    if not all(_is_number(v) for v in flat):
        bad = next(v for v in flat if not _is_number(v))
        raise CameraPathError(field, f"contains a non-number {bad!r}; {hint}")
    m = np.array(flat, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(m).all():
        raise CameraPathError(field, "contains NaN or infinity; every entry must be a finite number")
    if np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        raise CameraPathError(field, f"last row is {m[3].tolist()}, must be [0, 0, 0, 1] (a rigid camera-to-world)")
    r = m[:3, :3]
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > ORTHONORMAL_TOL or np.linalg.det(r) < 0:
        raise CameraPathError(
            field, f"rotation part is not a rotation (|R^T R - I| = {err:.3g}, det = {np.linalg.det(r):.3g}); "
                   "give an orthonormal right-handed rotation: no scale, shear or mirroring in the camera pose")
    return m


def parse_camera_path(d: dict, *, default_time: float | None = None) -> CameraPath:
    """Validate a nerfstudio camera-path dict -> CameraPath; raises CameraPathError naming the first bad field.

    Every camera needs a `render_time` (this product renders moments, so a silently assumed time would be a
    wrong shot); pass `default_time` to fill in the ones that lack it. `seconds`, keyframes and other viewer
    entries are ignored: the frame count is len(camera_path).
    """
    if not isinstance(d, dict):
        raise CameraPathError("", f"a camera path must be a JSON object, got {type(d).__name__}")
    if d.get("camera_type", "perspective") != "perspective":
        raise CameraPathError("camera_type", f"{d['camera_type']!r} is not supported; only 'perspective' renders")
    width, height = _size(d, "render_width"), _size(d, "render_height")
    fps = _finite(d, "fps", "fps", "give the frame rate as a positive number")
    if not MIN_FPS <= fps <= MAX_FPS:
        raise CameraPathError("fps", f"must be from {MIN_FPS:g} to {MAX_FPS:g} frames a second, got {fps:g}")
    if default_time is not None and not (math.isfinite(default_time) and 0.0 <= default_time <= 1.0):
        raise ValueError(f"default_time must be in [0, 1], got {default_time}")

    cams = d.get("camera_path")
    if not isinstance(cams, list):
        got = "missing" if "camera_path" not in d else f"a {type(cams).__name__}"
        raise CameraPathError("camera_path", f"must be a list of cameras, got {got}")
    if not cams:
        raise CameraPathError("camera_path", "is empty; a path needs at least one camera")

    c2w, fovs, times = [], [], []
    for i, cam in enumerate(cams):
        f = f"camera_path[{i}]"
        if not isinstance(cam, dict):
            raise CameraPathError(f, f"must be an object with camera_to_world, fov, render_time; got {cam!r}")
        if "camera_to_world" not in cam:
            raise CameraPathError(f"{f}.camera_to_world", "missing; give the camera pose as 16 numbers (row-major)")
        c2w.append(_matrix(cam["camera_to_world"], f"{f}.camera_to_world"))

        fov = _finite(cam, "fov", f"{f}.fov", "give the vertical field of view in degrees")
        if not 0.0 < fov < 180.0:
            raise CameraPathError(f"{f}.fov", f"{fov} is not a vertical field of view in degrees in (0, 180)")
        fovs.append(fov)

        if "aspect" in cam:
            aspect = _finite(cam, "aspect", f"{f}.aspect", "give width / height")
            want = width / height
            if aspect <= 0:
                raise CameraPathError(f"{f}.aspect", f"must be positive, got {aspect}")
            if abs(aspect - want) > ASPECT_TOL * want:
                raise CameraPathError(
                    f"{f}.aspect", f"{aspect:.4g} disagrees with render_width / render_height = {want:.4g}; "
                                   "fix the aspect or the render size (or drop aspect)")

        if "render_time" not in cam and default_time is not None:
            times.append(float(default_time))
            continue
        if "render_time" not in cam:
            raise CameraPathError(
                f"{f}.render_time", "missing; every camera needs the moment to render, a number in [0, 1] "
                                    "(0 = first captured frame, 1 = last); set render_time or pass a default time")
        t = _finite(cam, "render_time", f"{f}.render_time", "give a number in [0, 1]")
        if not 0.0 <= t <= 1.0:
            raise CameraPathError(f"{f}.render_time", f"{t} is outside [0, 1] (0 = first captured frame, 1 = last)")
        times.append(t)

    return CameraPath(width, height, fps, np.stack(c2w), np.array(fovs), np.array(times))


def read_camera_path(path: str | Path, *, default_time: float | None = None) -> CameraPath:
    """Read and validate a nerfstudio camera-path JSON file (a missing file raises FileNotFoundError)."""
    try:
        d = read_json(path)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CameraPathError("", f"{path} is not valid JSON ({e}); fix the file or export the path again") from e
    return parse_camera_path(d, default_time=default_time)


def write_camera_path(path: str | Path, cp: CameraPath) -> Path:
    """Write cp as nerfstudio camera-path JSON, atomically."""
    return write_json(path, cp.to_json())


# ------------------------------------------------------------------------------------------ scene cameras


def scene_cameras(transforms_path: str | Path) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
    """A scene's cameras from its transforms.json (or the folder holding it): c2w [N, 4, 4], times [N], intrinsics.

    Frames are returned in time order. Intrinsics are the scene's view camera (`cameras.view_camera` of the
    frames' own, else the top-level ones). Without any
    `time` entries the frames are taken as evenly spaced in time in file order.
    """
    p = Path(transforms_path)
    if p.is_dir():
        p = p / "transforms.json"
    return cameras_of(p.read_bytes(), str(p))


def cameras_of(transforms: bytes, p: str = "transforms.json") -> tuple[np.ndarray, np.ndarray, Intrinsics]:
    """`scene_cameras` of a transforms.json's bytes (read from a store); `p` names it in errors."""
    try:
        meta = json.loads(transforms)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p} is not valid JSON ({e})") from e
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{p} has no 'frames' list; is it a prepared scene's transforms.json?")
    try:
        c2w = np.array([fr["transform_matrix"] for fr in frames], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{p}: every frame needs a 4x4 transform_matrix ({e})") from e
    if c2w.shape[1:] != (4, 4) or not np.isfinite(c2w).all():
        raise ValueError(f"{p}: transform_matrix must be 4x4 finite numbers, got shape {c2w.shape[1:]}")

    has_time = ["time" in fr for fr in frames]
    if all(has_time):
        times = np.array([float(fr["time"]) for fr in frames])
    elif not any(has_time):
        times = np.linspace(0.0, 1.0, len(frames)) if len(frames) > 1 else np.zeros(1)
    else:
        raise ValueError(f"{p}: only some frames have a 'time'; give every frame one or none")
    order = np.argsort(times, kind="stable")  # presets sweep in capture order, i.e. time order

    try:
        cams = [Intrinsics.of_frame(meta, fr) for fr in frames]
    except KeyError as e:
        raise ValueError(f"{p}: no intrinsics (fl_x, fl_y, cx, cy, w, h) for every frame, at the top level or its "
                         f"own ({e} is missing)") from None
    return c2w[order], np.clip(times[order], 0.0, 1.0), view_camera(cams)
