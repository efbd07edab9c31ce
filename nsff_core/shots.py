"""Preset shots: camera paths generated from a scene's own captured cameras, so they stay where the capture saw
the scene: `bullet` (frozen time, swept along the captured arc), `slowmo` (the same sweep while time advances
slowly), `spiral` (LLFF-style loop around the average camera) and `replay` (the capture itself). A `Shot` says
which one and how; `shot_path` turns it and the cameras into a `camera_paths.CameraPath`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nsff_core.camera_paths import CameraPath
from nsff_core.cameras import Intrinsics

SHOT_PRESETS = ("bullet", "slowmo", "spiral", "replay")
# how far a bullet or slowmo sweep goes past the seen azimuths at each end, as a share of their range, unless a
# user widens it: beyond them the scene was never seen, and a render there is streaks
SWEEP_EXTEND = 0.0


@dataclass(frozen=True)
class Shot:
    """A preset shot: which preset, how many frames at what rate, the moment(s) it shows, how far a sweep goes
    past the seen azimuths (`extend`), and the output size (None: the scene's working size)."""

    name: str = "bullet"
    frames: int = 60
    fps: float = 30.0
    time: float = 0.5  # the frozen moment (bullet, spiral) or the start (slowmo)
    time_end: float | None = None  # slowmo: the moment reached at the end (None: time + 0.25)
    extend: float = SWEEP_EXTEND
    width: int | None = None
    height: int | None = None


OUTPUT_SIZES = ("working", "source")  # named sizes a render may ask for, beside an explicit WxH
DEFAULT_SIZE = "source"  # a shot without a size of its own (a preset without width and height): the footage's
MAX_SOURCE_SIDE = 1080  # "source" is capped to this many pixels on its long side (the render time grows with them)


def output_size(spec: str, asked: tuple[int, int], working: tuple[int, int], source: tuple[int, int] | None
                ) -> tuple[int, int]:
    """The (width, height) a render is asked for by `spec`: "working" (the scene's working size), "source" (the
    clip's own, `source`, where the run keeps its frames at that size, else the working size, which is then the
    clip's own; at most MAX_SOURCE_SIDE on its long side, the aspect kept, even), "WxH" (even numbers: H.264 needs
    them), or "" (the path's own, `asked`)."""
    if not spec:
        return asked
    if spec == "source" and source:
        w, h = source
        s = min(1.0, MAX_SOURCE_SIDE / max(w, h))
        return (w, h) if s == 1.0 else (2 * round(w * s / 2), 2 * round(h * s / 2))
    if spec in OUTPUT_SIZES:
        return tuple(working)
    try:
        w, h = (int(x) for x in spec.lower().split("x"))
    except ValueError:
        raise ValueError(f"size {spec!r}: give {' or '.join(OUTPUT_SIZES)} or WIDTHxHEIGHT, e.g. 640x360") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192) or w % 2 or h % 2:
        raise ValueError(f"size {w}x{h}: width and height must be even numbers from 16 to 8192 (H.264 needs even)")
    return w, h


def size_asked(size: str | None, posted_path: bool, preset_sized: bool) -> str:
    """The size spec a render goes by: its own `size`, else the path's own size where the studio posted a path
    or gave the preset a width or height, else DEFAULT_SIZE (the footage's)."""
    if size:
        return size
    return "" if posted_path or preset_sized else DEFAULT_SIZE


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


def shot_path(shot: Shot, c2w: np.ndarray, times: np.ndarray, intr: Intrinsics) -> CameraPath:
    """A render path for `shot` from captured cameras c2w [N, 4, 4] (time order) with times [N] and intrinsics intr.

    bullet  frozen at `time`; sweeps once across the azimuths the captured cameras saw about the focus point
            (see focus_point), at their distance and height, widened by `extend` x that range at each end (0:
            only where the scene was seen); every camera looks at the focus with the mean captured up. A
            capture that did not circle its focus (`looks_at_focus`: it tracked or dollied past the subject)
            is swept along its cameras' main axis instead, each camera looking as the captured ones there.
    slowmo  the bullet sweep while time ramps linearly from `time` to `time_end` (default time + 0.25).
    spiral  a loop around the average camera looking at the focus point, frozen at `time`.
    replay  the captured cameras at their own times (`shot.frames` is ignored).
    The field of view is the captured vertical one; width/height default to intr's; times are clipped to [0, 1].
    """
    if shot.name not in SHOT_PRESETS:
        raise ValueError(f"unknown shot preset {shot.name!r}; choose one of {', '.join(SHOT_PRESETS)}")
    c2w = np.asarray(c2w, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(c2w) == 0 or times.shape != (len(c2w),):
        raise ValueError(f"need c2w [N, 4, 4] and times [N] with N >= 1, got {c2w.shape} and {times.shape}")
    if not (np.isfinite(c2w).all() and np.isfinite(times).all()):
        raise ValueError("captured cameras and times must be finite")
    if int(shot.frames) != shot.frames or shot.frames < 1:
        raise ValueError(f"frames must be a positive integer, got {shot.frames}")
    frames = int(shot.frames)
    if shot.extend < 0:
        raise ValueError(f"extend must be >= 0, got {shot.extend}")
    width = intr.width if shot.width is None else int(shot.width)
    height = intr.height if shot.height is None else int(shot.height)
    fov = math.degrees(2 * math.atan(intr.height / (2 * intr.fy)))  # vertical fov does not change on resizing

    if shot.name == "replay":
        return CameraPath(width, height, shot.fps, c2w, np.full(len(c2w), fov), np.clip(times, 0.0, 1.0))

    t0 = float(np.clip(shot.time, 0.0, 1.0))
    t1 = float(np.clip(t0 + 0.25 if shot.time_end is None else shot.time_end, 0.0, 1.0))
    focus, up = focus_point(c2w), _mean_up(c2w)
    if shot.name == "spiral":
        out = np.stack([_look_at(e, focus, up) for e in _spiral(c2w, focus, up, frames)])
    else:
        out = _sweep(c2w, focus, up, frames, float(shot.extend), looks_at_focus(c2w, focus, up, intr))
    t = np.linspace(t0, t1, frames) if shot.name == "slowmo" else np.full(frames, t0)
    return CameraPath(width, height, shot.fps, out, np.full(frames, fov), t)
