"""Camera paths for rendering: nerfstudio's camera-path JSON, and presets built from a scene's own cameras.

A camera path is one camera per output frame: an OpenGL camera-to-world (the scene's world frame, as in
`transforms.json`), a vertical field of view and a render time in [0, 1]. The JSON is nerfstudio's
(`ns-render camera-path` / the viewer's "export path"):

    {"camera_type": "perspective", "render_width": W, "render_height": H, "fps": 30, "seconds": 2,
     "camera_path": [{"camera_to_world": [16 floats, row-major 4x4], "fov": 50.0, "aspect": W / H,
                      "render_time": 0.5}, ...]}

Presets (`preset_path`) are generated from the captured cameras, so they stay where the capture saw the scene:
`bullet` (frozen time, sweep along the captured arc and a little beyond), `slowmo` (the same sweep while time
advances slowly), `spiral` (LLFF-style loop around the average camera) and `replay` (the capture itself).
"""
from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nsff_core.cameras import Intrinsics
from nsff_core.files import read_json, write_json

PRESETS = ("bullet", "slowmo", "spiral", "replay")
# how far a bullet or slowmo sweep goes past the seen azimuths at each end, as a share of their range, unless a
# user widens it: beyond them the scene was never seen, and a render there is streaks
SWEEP_EXTEND = 0.0

MAX_RENDER_SIZE = 4096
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
        if int(self.width) < 1 or int(self.height) < 1 or not float(self.fps) > 0:
            raise ValueError(f"need a positive size and fps, got {self.width}x{self.height} at {self.fps} fps")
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
    if fps <= 0:
        raise CameraPathError("fps", f"must be positive, got {fps}")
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

    Frames are returned in time order. Intrinsics are the top-level ones, else the first frame's. Without any
    `time` entries the frames are taken as evenly spaced in time in file order.
    """
    p = Path(transforms_path)
    if p.is_dir():
        p = p / "transforms.json"
    try:
        meta = read_json(p)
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

    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    src = meta if all(k in meta for k in keys) else frames[0]
    if not all(k in src for k in keys):
        raise ValueError(f"{p}: no intrinsics (fl_x, fl_y, cx, cy, w, h) at the top level or in the first frame")
    return c2w[order], np.clip(times[order], 0.0, 1.0), Intrinsics.from_json(src)


# ----------------------------------------------------------------------------------------------- presets


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """OpenGL c2w [4, 4] at eye looking at target, rolled so `up` points up (any up if it is along the view)."""
    back = eye - target
    n = np.linalg.norm(back)
    if n < 1e-12:
        raise ValueError(f"a camera at {eye.tolist()} sits on the point it should look at")
    back = back / n
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-6:  # looking straight along up: roll is arbitrary, pick the least aligned axis
        right = np.cross(np.eye(3)[np.argmin(np.abs(back))], back)
    right = _unit(right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, np.cross(back, right), back, eye
    return c2w


def focus_point(c2w: np.ndarray) -> np.ndarray:
    """The point [3] closest (least squares) to all optical axes of c2w [N, 4, 4]: where the capture looked.

    When the axes are (nearly) parallel or meet behind the cameras, there is no such point; then it is a point
    ahead along the mean viewing direction, as far as the cameras' spread (1 if they all coincide).
    """
    c = c2w[:, :3, 3]
    d = _unit(-c2w[:, :3, 2])  # OpenGL cameras look along -z
    proj = np.eye(3) - d[:, :, None] * d[:, None, :]  # [N, 3, 3]: removes the along-axis part of an offset
    a = proj.sum(0)
    b = (proj @ c[:, :, None]).sum(0)[:, 0]
    if np.linalg.eigvalsh(a / len(c))[0] > 1e-6:  # ~ squared angular spread of the axes: 1e-6 ~ 0.06 degrees
        p = np.linalg.solve(a, b)
        if np.median(((p - c) * d).sum(-1)) > 0:
            return p
    spread = float(np.linalg.norm(c - c.mean(0), axis=1).max())
    return c.mean(0) + (spread if spread > 0 else 1.0) * _unit(d.mean(0))


def _mean_up(c2w: np.ndarray) -> np.ndarray:
    up = c2w[:, :3, 1].mean(0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 1.0, 0.0])


def _fit_along(u: np.ndarray, y: np.ndarray, lo: float, hi: float):
    """Least-squares polynomials y(u), u [N] -> y [N, K], as a function of q [M] giving [M, K]; outside
    [lo, hi] (the seen range of u) each holds its end value, so an extended sweep keeps the distance and
    height it had at the end instead of following a polynomial's growth."""
    n_distinct = len(np.unique(np.round(u, 12)))
    deg = min(2, max(0, n_distinct // 4), n_distinct - 1)  # ~4 cameras a coefficient: jitter averages out
    if hi - lo <= 1e-12 or deg == 0:
        mean = y.mean(0)
        return lambda q: np.repeat(mean[None], len(np.atleast_1d(q)), axis=0)
    polys = [np.polynomial.Polynomial.fit(u, y[:, k], deg, domain=[lo, hi]) for k in range(y.shape[1])]
    return lambda q: np.stack([p(np.clip(q, lo, hi)) for p in polys], axis=-1)


def looks_at_focus(c2w: np.ndarray, focus: np.ndarray, up: np.ndarray, intr: Intrinsics) -> bool:
    """Whether a capture c2w [N, 4, 4] circled its focus point: it lies ahead of 90% of the cameras within a
    quarter of the narrower field of view of their optical axes, and no camera sits near the up axis through
    it. A camera that tracked a subject, or dollied past one, has a focus it never looked at (the
    least-squares meeting point of nearly parallel axes), and a sweep turned towards it leaves the seen views.
    """
    o = c2w[:, :3, 3] - focus
    h = o @ up
    rho = np.linalg.norm(o - h[:, None] * up, axis=1)
    if rho.min() < 0.1 * np.linalg.norm(o, axis=1).max():  # azimuth about the focus is ill-defined there
        return False
    to_focus = _unit(-o)
    off_axis = np.degrees(np.arccos(np.clip((to_focus * _unit(-c2w[:, :3, 2])).sum(-1), -1.0, 1.0)))
    fov = 2 * math.degrees(math.atan(min(intr.width / (2 * intr.fx), intr.height / (2 * intr.fy))))
    return float(np.percentile(off_axis, 90)) <= fov / 4


def capture_kind(c2w: np.ndarray, intr: Intrinsics) -> str:
    """"orbit" when the cameras c2w [N, 4, 4] circled their focus point (`looks_at_focus`), else "track": how a
    bullet or slowmo preset sweeps them."""
    return "orbit" if looks_at_focus(c2w, focus_point(c2w), _mean_up(c2w), intr) else "track"


def _sweep_curve(centres: np.ndarray, focus: np.ndarray, up: np.ndarray, extend: float, orbit: bool):
    """The sweep through the region the capture saw, centres [N, 3] in capture order (N >= 2): (curve, u, uq),
    curve(q) the centres [M, 3] for q [M] in [0, 1], from one end of the seen range to the other in the
    capture's net direction, u [N] the captured cameras' sweep parameter and uq(q) that of curve(q).

    With `orbit` the parameter is the azimuth about the focus and up axis, and the distance from the axis and
    the height are fitted as functions of it; otherwise it is the position along the centres' main axis, with
    the other two coordinates fitted. Either way a capture that went back and forth, or sped up, gives one
    monotonic sweep over what it saw (not a path along the distance it travelled), and an orbit stays an
    orbit. `extend` widens the seen range by that share at each end.
    """
    o = centres - focus
    h = o @ up
    perp = o - h[:, None] * up
    if orbit:
        e1 = _unit(perp[0])
        e2 = np.cross(up, e1)
        u = np.unwrap(np.arctan2(perp @ e2, perp @ e1))  # in capture order: no jump between neighbours
        rest = np.stack([np.linalg.norm(perp, axis=1), h], axis=1)

        def point(uq: np.ndarray, r: np.ndarray) -> np.ndarray:
            return (focus + np.maximum(r[:, 0], 0.0)[:, None] * (np.cos(uq)[:, None] * e1 + np.sin(uq)[:, None] * e2)
                    + r[:, 1:2] * up)
    else:
        mean, axes = _main_axes(centres)
        u = (centres - mean) @ axes[0]
        rest = (centres - mean) @ axes[1:].T

        def point(uq: np.ndarray, r: np.ndarray) -> np.ndarray:
            return mean + uq[:, None] * axes[0] + r @ axes[1:]
    lo, hi = float(u.min()), float(u.max())
    # an orbit's distance and height are smooth in the azimuth: polynomials; a track bends where it bends:
    # the cameras' own positions, averaged near each place on the axis
    fit = _fit_along(u, rest, lo, hi) if orbit else (lambda uq: _kernel_mean(rest, u, uq))
    way = 1.0 if np.polyfit(np.arange(len(u)), u, 1)[0] >= 0 else -1.0  # the way the capture went, net
    start, end = (lo, hi)[::int(way)]
    start, end = start - way * extend * (hi - lo), end + way * extend * (hi - lo)

    def uq(q: np.ndarray) -> np.ndarray:
        return start + (end - start) * np.asarray(q, dtype=np.float64)

    return (lambda q: point(uq(q), fit(uq(q)))), u, uq


def _main_axes(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean [3], axes [3, 3]) of centres [N, 3]: the rows of axes are their principal directions, main first."""
    mean = centres.mean(0)
    return mean, np.linalg.svd(centres - mean)[2]


def _longest_pass(centres: np.ndarray, turn: float = 0.05) -> np.ndarray:
    """Indices of the pass with the most cameras among centres [N, 3] (capture order): a pass runs one way
    along the main axis, and ends where the camera has come back by `turn` x the span from its farthest point.
    A track that hooks away at the end is not one line: sweeping it all would cross unseen space."""
    mean, axes = _main_axes(centres)
    u = (centres - mean) @ axes[0]
    tol = turn * max(float(np.ptp(u)), 1e-12)
    cuts, start, way, far = [0], 0, 0.0, u[0]
    for i in range(1, len(u)):
        step = u[i] - far
        if way == 0.0:
            if abs(step) > tol:
                way, far = np.sign(step), u[i]
        elif step * way > 0:
            far = u[i]
        elif -step * way > tol:  # turned back: the pass ended at its farthest point
            end = start + int(np.argmax(way * u[start:i + 1]))
            cuts.append(end)
            start, way, far = end, -way, u[i]
    cuts.append(len(u) - 1)
    runs = [np.arange(a, b + 1) for a, b in zip(cuts[:-1], cuts[1:])]
    return max(runs, key=len)


def _kernel_weights(u: np.ndarray, uq: np.ndarray) -> np.ndarray:
    """[M, N] Gaussian weights of the captured parameters u [N] at uq [M] (held at the ends beyond the seen
    range), an eighth of that range wide, each row summing to 1."""
    lo, hi = float(u.min()), float(u.max())
    w = np.exp(-0.5 * ((np.clip(uq, lo, hi)[:, None] - u[None]) / max((hi - lo) / 8, 1e-9)) ** 2)
    return w / w.sum(1, keepdims=True)


def _kernel_mean(y: np.ndarray, u: np.ndarray, uq: np.ndarray) -> np.ndarray:
    """y [N, K] at u [N], averaged at uq [M] (`_kernel_weights`) -> [M, K]."""
    return _kernel_weights(u, uq) @ y


def _mean_rotations(rot: np.ndarray, u: np.ndarray, uq: np.ndarray) -> np.ndarray:
    """Rotations [M, 3, 3] at parameters uq [M]: the captured rotations rot [N, 3, 3] at u [N] averaged
    (`_kernel_weights`) and projected back onto rotations (the chordal mean). Each is a blend of captured
    orientations, so it looks where the capture did."""
    m = np.einsum("mn,nij->mij", _kernel_weights(u, uq), rot)
    U, _, Vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, -1] *= d[:, None]
    return U @ Vt


def _sweep(c2w: np.ndarray, focus: np.ndarray, up: np.ndarray, frames: int, extend: float,
           orbit: bool) -> np.ndarray:
    """frames cameras [F, 4, 4] at constant speed along the sweep through the seen region (`_sweep_curve`):
    looking at the focus with `up` when the capture circled it (`orbit`), else looking the way the captured
    cameras at that place on the sweep did."""
    if not orbit and len(c2w) > 2:
        c2w = c2w[_longest_pass(c2w[:, :3, 3])]
    centres = c2w[:, :3, 3]
    if len(centres) == 1:
        return np.repeat(_look_at(centres[0], focus, up)[None] if orbit else c2w, frames, axis=0)
    curve, u, param = _sweep_curve(centres, focus, up, extend, orbit)
    q = np.linspace(0.0, 1.0, 4097)
    pts = curve(q)
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    # resample by the curve's own arc length: constant camera speed even where the capture sped up
    if length[-1] <= 1e-12:
        qf = np.zeros(frames)
    else:
        qf = np.interp(np.linspace(0.0, length[-1], frames) if frames > 1 else [length[-1] / 2], length, q)
    eyes = curve(qf)
    if orbit:
        return np.stack([_look_at(e, focus, up) for e in eyes])
    out = np.repeat(np.eye(4)[None], frames, axis=0)
    out[:, :3, :3] = _mean_rotations(c2w[:, :3, :3], u, param(qf))
    out[:, :3, 3] = eyes
    return out


def _spiral(c2w: np.ndarray, focus: np.ndarray, up: np.ndarray, frames: int) -> np.ndarray:
    """frames centres [F, 3] on one closed loop around the mean centre, in the average camera's image plane.

    Radii along the average camera's right and up axes are the 90th percentile of the centres' offsets along
    each (as LLFF does), so the loop stays where the capture went; the smaller radius is kept at least a
    quarter of the larger so a purely sideways capture still gets a loop, not a line.
    """
    c = c2w[:, :3, 3]
    mean = c.mean(0)
    avg = _look_at(mean, focus, up) if np.linalg.norm(mean - focus) > 1e-12 else c2w[0]
    right, cam_up = avg[:3, 0], avg[:3, 1]
    off = c - mean
    r = np.array([np.percentile(np.abs(off @ right), 90), np.percentile(np.abs(off @ cam_up), 90)])
    if r.max() <= 1e-12:
        r[:] = 0.05 * max(float(np.linalg.norm(focus - mean)), 1e-3)  # a single viewpoint: a small loop
    r = np.maximum(r, 0.25 * r.max())
    theta = np.linspace(0.0, 2 * np.pi, frames, endpoint=False)  # endpoint excluded: the loop plays seamlessly
    return mean + r[0] * np.cos(theta)[:, None] * right + r[1] * np.sin(theta)[:, None] * cam_up


def preset_path(name: str, c2w: np.ndarray, times: np.ndarray, intr: Intrinsics, *, frames: int = 60,
                fps: float = 30.0, time: float = 0.5, time_end: float | None = None, extend: float = SWEEP_EXTEND,
                width: int | None = None, height: int | None = None) -> CameraPath:
    """A render path from captured cameras c2w [N, 4, 4] (time order) with times [N] and intrinsics intr.

    bullet  frozen at `time`; sweeps once across the azimuths the captured cameras saw about the focus point
            (see focus_point), at their distance and height, widened by `extend` x that range at each end (0:
            only where the scene was seen); every camera looks at the focus with the mean captured up. A
            capture that did not circle its focus (`looks_at_focus`: it tracked or dollied past the subject)
            is swept along its cameras' main axis instead, each camera looking as the captured ones there.
    slowmo  the bullet sweep while time ramps linearly from `time` to `time_end` (default time + 0.25).
    spiral  a loop around the average camera looking at the focus point, frozen at `time`.
    replay  the captured cameras at their own times (`frames` is ignored).
    The field of view is the captured vertical one; width/height default to intr's; times are clipped to [0, 1].
    """
    if name not in PRESETS:
        raise ValueError(f"unknown camera path preset {name!r}; choose one of {', '.join(PRESETS)}")
    c2w = np.asarray(c2w, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(c2w) == 0 or times.shape != (len(c2w),):
        raise ValueError(f"need c2w [N, 4, 4] and times [N] with N >= 1, got {c2w.shape} and {times.shape}")
    if not (np.isfinite(c2w).all() and np.isfinite(times).all()):
        raise ValueError("captured cameras and times must be finite")
    if int(frames) != frames or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames}")
    frames = int(frames)
    if extend < 0:
        raise ValueError(f"extend must be >= 0, got {extend}")
    width = intr.width if width is None else int(width)
    height = intr.height if height is None else int(height)
    fov = math.degrees(2 * math.atan(intr.height / (2 * intr.fy)))  # vertical fov does not change on resizing

    if name == "replay":
        return CameraPath(width, height, fps, c2w, np.full(len(c2w), fov), np.clip(times, 0.0, 1.0))

    t0 = float(np.clip(time, 0.0, 1.0))
    t1 = float(np.clip(t0 + 0.25 if time_end is None else time_end, 0.0, 1.0))
    focus, up = focus_point(c2w), _mean_up(c2w)
    if name == "spiral":
        out = np.stack([_look_at(e, focus, up) for e in _spiral(c2w, focus, up, frames)])
    else:
        out = _sweep(c2w, focus, up, frames, float(extend), looks_at_focus(c2w, focus, up, intr))
    t = np.linspace(t0, t1, frames) if name == "slowmo" else np.full(frames, t0)
    return CameraPath(width, height, fps, out, np.full(frames, fov), t)
