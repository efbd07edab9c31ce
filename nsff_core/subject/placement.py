"""Where a subject is: its depth in each frame from the cues a capture gives, each with its spread, combined.

Cues (each a `Cue`: a depth along the frame's view axis and its spread, the same unit as the cameras):
    track     the rays through the subject's silhouette centroid in frames n - w .. n + w meet its path: a point
              moving at constant velocity, X(t) = X + V (t - t_n), nearest every ray in least squares (trajectory
              triangulation, Avidan & Shashua 2000; with V = 0, plain triangulation)
    fixation  a capture circles its subject: where the optical axes of frames n - w .. n + w meet (least
              squares), when that point lies on the subject's silhouette in frame n
    contact   a subject standing on the static scene: the depth the static surface has just below the lowest
              pixels of its silhouette (the frame's depth map there)
    field     the trained fields' own depth inside the silhouette: the fallback (the fields put a subject on the
              wall behind it, so it gets a wide spread)
    size      a rigid subject's apparent size goes as 1 / depth: k / sqrt(area), k fitted to the other cues
A cue's spread comes from its own conditioning (the least squares' covariance, the spread of the depths it read);
the cues of a frame are combined inverse-variance weighted after dropping any more than `OUTLIER` spreads from
their weighted median, and the combined depths are smoothed over time.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from nsff_core.cameras import Intrinsics
from nsff_core.config import SubjectConfig
from nsff_core.images import grow_mask

OUTLIER = 3.0  # a cue further than this many (combined) spreads from the frame's weighted median is dropped
FIELD_SPREAD = 0.3  # the field cue's spread, a share of its depth at least: it is the fallback
CONTACT_SPREAD = 0.1  # the contact cue's, at least: it assumes the subject stands on what is below it
MIN_SPREAD = 0.02  # no cue is trusted to better than this share of its depth (the centroid is not the centre)
NEAREST = 0.2  # no subject is nearer the camera than this share of the depth of what it hides
CENTROID_PX = 1.0  # how far a silhouette's centroid may lie from its centre's projection (pixels): a line's noise


@dataclass(frozen=True)
class Cue:
    name: str
    depth: float
    spread: float

    def to_json(self) -> dict:
        return asdict(self)


def view_depth(X: np.ndarray, c2w: np.ndarray) -> float:
    """The depth of point X [3] along camera c2w's [4, 4] (OpenGL: looks along -z) view axis."""
    return float(-((X - c2w[:3, 3]) @ c2w[:3, :3])[2])


def nearest_point(origins: np.ndarray, directions: np.ndarray, times: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """The point nearest K lines in least squares: origins [K, 3], directions [K, 3] (any length). With `times`
    [K] the point moves, X + V t, and (X, V) are fitted together (6 unknowns; needs K >= 3 lines not all in one
    plane with the motion). -> (X [3], the covariance of X per unit residual variance [3, 3], the rms distance
    of the lines from the fitted point(s))."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # [K, 3, 3]: projectors onto each line's normal plane
    if times is None:
        A, b = P.sum(0), (P @ origins[:, :, None]).sum(0)[:, 0]
        X = np.linalg.lstsq(A, b, rcond=None)[0]
        cov = np.linalg.pinv(A)
        resid = np.einsum("kij,kj->ki", P, X[None] - origins)
    else:
        t = np.asarray(times, dtype=np.float64)
        J = np.concatenate([P, P * t[:, None, None]], 2)  # [K, 3, 6]: residual = P (X + V t - o)
        A = np.einsum("kji,kjl->il", J, J)
        b = np.einsum("kji,kj->i", J, np.einsum("kij,kj->ki", P, origins))
        sol = np.linalg.lstsq(A, b, rcond=None)[0]
        X, cov = sol[:3], np.linalg.pinv(A)[:3, :3]
        resid = np.einsum("kij,j->ki", J, sol) - np.einsum("kij,kj->ki", P, origins)
    rms = float(np.sqrt((resid ** 2).sum(1).mean()))
    return X, cov, rms


def _spread(cov: np.ndarray, rms: float, lines: int, unknowns: int, c2w: np.ndarray, depth: float,
            noise: float) -> float:
    """The depth spread of a least-squares point: the residual variance (each line's residual has 2 degrees of
    freedom), at least that of `noise` radians at the depth (a near-degenerate fit has no residual to show its
    doubt), through its covariance cov [3, 3] along c2w's view axis; at least MIN_SPREAD of the depth."""
    axis = c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
    per_line = max(lines * rms ** 2 / max(2 * lines - unknowns, 1), (noise * depth) ** 2)
    return max(float(np.sqrt(per_line * float(axis @ cov @ axis))), MIN_SPREAD * depth)


def track_cue(c2w: np.ndarray, rays: np.ndarray, times: np.ndarray, n: int, noise: float) -> Cue | None:
    """The track cue of frame n: c2w [K, 4, 4] the window's cameras, rays [K, 3] the world directions through
    the subject's centroid in each, times [K] their times (frame n's at index n of the window), `noise` the
    rays' angular noise (radians). None when the window has fewer than 4 frames or the point is behind frame n's
    camera."""
    if len(c2w) < 4:
        return None
    tau = times - times[n]
    X, cov, rms = nearest_point(c2w[:, :3, 3], rays, tau)
    depth = view_depth(X, c2w[n])
    if depth <= 0:
        return None
    return Cue("track", depth, _spread(cov, rms, len(c2w), 6, c2w[n], depth, noise))


def fixation_cue(c2w: np.ndarray, n: int, on_subject, noise: float) -> Cue | None:
    """The fixation cue of frame n of the window c2w [K, 4, 4]: where the optical axes meet, if
    `on_subject(X)` (X [3] world) says that point lies on frame n's silhouette; None otherwise. `noise`: how far
    (radians) a camera's aim may be off the subject."""
    if len(c2w) < 3:
        return None
    X, cov, rms = nearest_point(c2w[:, :3, 3], -c2w[:, :3, 2])
    depth = view_depth(X, c2w[n])
    if depth <= 0 or not on_subject(X):
        return None
    return Cue("fixation", depth, _spread(cov, rms, len(c2w), 3, c2w[n], depth, noise))


def contact_cue(mask: np.ndarray, depth: np.ndarray, gap_px: int = 1, rows: int = 4) -> Cue | None:
    """Where the subject meets the static scene below it: mask [H, W] bool its silhouette, depth [H, W] the
    frame's depth map (the static scene's where the subject is not). Under each column of the silhouette's lowest
    tenth, the ground's disparity 1 / depth over rows `gap_px` .. `gap_px + rows` below its lowest pixel (outside
    the mask) is fitted as a line in the row (a plane's disparity is linear in it) and read at the silhouette's
    lower edge -> the median over the columns, its spread their median absolute deviation. None when fewer
    than 3 columns reach the ground in the image."""
    H, W = mask.shape
    ys, xs = np.nonzero(mask)
    if not len(ys):
        return None
    bottom = np.full(W, -1)
    np.maximum.at(bottom, xs, ys)
    low = np.nonzero(bottom >= ys.max() - max(1, int(0.1 * (ys.max() - ys.min() + 1))))[0]
    values = []
    for x in low:
        rows_below = [y for y in range(bottom[x] + gap_px, min(H, bottom[x] + gap_px + rows))
                      if not mask[y, x] and depth[y, x] > 0]
        if len(rows_below) < 2:
            continue
        v = np.array(rows_below, dtype=np.float64) + 0.5
        slope, intercept = np.polyfit(v, 1.0 / depth[rows_below, x].astype(np.float64), 1)
        disparity = slope * (bottom[x] + 1.0) + intercept  # at the lower edge of the silhouette's lowest pixel
        if disparity > 0:
            values.append(1.0 / disparity)
    if len(values) < 3:
        return None
    v = np.array(values)
    med = float(np.median(v))
    mad = 1.4826 * float(np.median(np.abs(v - med)))
    return Cue("contact", med, max(mad, CONTACT_SPREAD * med))


def field_cue(mask: np.ndarray, depth: np.ndarray) -> Cue | None:
    """The fields' own depth over the silhouette: the median of depth [H, W] inside mask [H, W], with at least
    FIELD_SPREAD of it as its spread."""
    v = depth[mask & (depth > 0)]
    if not len(v):
        return None
    med = float(np.median(v))
    return Cue("field", med, max(FIELD_SPREAD * med, 1.4826 * float(np.median(np.abs(v - med)))))


def background_depth(mask: np.ndarray, depth: np.ndarray, inner_px: int = 2, outer_px: int = 6) -> float | None:
    """The depth of what a silhouette hides: the 90th percentile of depth [H, W] over a ring `inner_px` ..
    `outer_px` pixels outside mask [H, W] (None where the ring has no depth)."""
    ring = grow_mask(mask, outer_px) & ~grow_mask(mask, inner_px) & (depth > 0)
    return float(np.percentile(depth[ring], 90)) if ring.any() else None


def plausible(cues: list[Cue], background: float | None, nearest: float = NEAREST) -> list[Cue]:
    """The cues that put the subject in front of what it hides (at most 5% behind `background`) and no nearer
    than `nearest` of that depth (a degenerate fit collapses toward the cameras); all of them without a
    background depth."""
    if background is None:
        return cues
    return [c for c in cues if nearest * background <= c.depth <= 1.05 * background]


def combine(cues: list[Cue]) -> Cue | None:
    """One frame's cues -> the inverse-variance weighted depth of those within OUTLIER spreads of the weighted
    median, named by the cue that weighs most (None without cues)."""
    if not cues:
        return None
    d = np.array([c.depth for c in cues])
    w = np.array([1.0 / c.spread ** 2 for c in cues])
    order = np.argsort(d)
    cum = np.cumsum(w[order])
    median = d[order][np.searchsorted(cum, 0.5 * cum[-1])]
    s = np.array([c.spread for c in cues])
    keep = np.abs(d - median) <= OUTLIER * np.sqrt(s ** 2 + s[np.argmax(w)] ** 2)
    depth = float((w[keep] * d[keep]).sum() / w[keep].sum())
    best = cues[int(np.argmax(np.where(keep, w, -1)))]
    return Cue(best.name, depth, float(1.0 / np.sqrt(w[keep].sum())))


def size_cues(depths: np.ndarray, spreads: np.ndarray, sizes: np.ndarray) -> list[Cue | None]:
    """Size constancy: frames' depths [N] and spreads [N] from the other cues (nan where none), the silhouette's
    sqrt(area) [N] (pixels, 0 where absent) -> per frame the depth k / size, k the inverse-variance weighted median
    of depth x size, its spread that of depth x size over the frames (a subject that changes its size shows it)."""
    ok = np.isfinite(depths) & (sizes > 0)
    if ok.sum() < 3:
        return [None] * len(depths)
    ks = depths[ok] * sizes[ok]
    order = np.argsort(ks)
    cum = np.cumsum(1.0 / spreads[ok][order] ** 2)
    k = float(ks[order][np.searchsorted(cum, 0.5 * cum[-1])])
    rel = 1.4826 * float(np.median(np.abs(ks / k - 1.0)))
    return [Cue("size", k / s, max(rel, MIN_SPREAD) * k / s) if s > 0 else None for s in sizes]


def smooth(depths: np.ndarray, spreads: np.ndarray, window: int) -> np.ndarray:
    """Depths [N] (nan where none) smoothed over time: each the inverse-variance weighted mean of its frame's
    -+ window neighbours' that lie within OUTLIER spreads of their median; nan stays nan."""
    out = depths.copy()
    for n in np.nonzero(np.isfinite(depths))[0]:
        lo, hi = max(0, n - window), min(len(depths), n + window + 1)
        d, s = depths[lo:hi], spreads[lo:hi]
        ok = np.isfinite(d)
        d, s = d[ok], s[ok]
        keep = np.abs(d - np.median(d)) <= OUTLIER * s
        if keep.any():
            w = 1.0 / s[keep] ** 2
            out[n] = float((w * d[keep]).sum() / w.sum())
    return out


def lift_pixels(uv: np.ndarray, depth: np.ndarray, c2w: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixels uv [..., 2] at view-axis depths [...] of camera c2w [4, 4] (OpenGL) -> world points [..., 3]."""
    cam = np.stack([(uv[..., 0] - intr.cx) / intr.fx * depth, -(uv[..., 1] - intr.cy) / intr.fy * depth, -depth], -1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def ray_through(c2w: np.ndarray, intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    """The world direction [3] (not unit) of the ray of camera c2w [4, 4] through pixel uv [2]."""
    return lift_pixels(uv, np.float64(1.0), c2w, intr) - c2w[:3, 3]


def place_frames(labels: np.ndarray, depths: np.ndarray, c2w: np.ndarray, intrinsics: list[Intrinsics],
                 times: np.ndarray, cfg: SubjectConfig) -> dict[int, dict[int, dict]]:
    """Every subject's placement in every frame it is in: labels [N, H, W] (0: none, k: subject k), the frames' depth
    maps [N, H, W], cameras c2w [N, 4, 4], intrinsics, times [N] -> {frame: {id: {cues, depth, spread, cue, area,
    centroid_px}}}; depth nan where no cue holds."""
    N = len(labels)
    out: dict[int, dict[int, dict]] = {n: {} for n in range(N)}
    ids = sorted(set(np.unique(labels).tolist()) - {0})
    for k in ids:
        present = [n for n in range(N) if (labels[n] == k).any()]
        cues, cent = {}, {}
        for n in present:
            ys, xs = np.nonzero(labels[n] == k)
            cent[n] = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
        for n in present:
            m = labels[n] == k
            window = [j for j in range(n - cfg.window, n + cfg.window + 1) if j in cent]
            found = []
            noise = CENTROID_PX / intrinsics[n].fx
            found.append(track_cue(c2w[window], np.stack([ray_through(c2w[j], intrinsics[j], cent[j]) for j in window]),
                                      times[window], window.index(n), noise))
            near = [j for j in range(n - cfg.window, n + cfg.window + 1) if 0 <= j < N]
            # a camera aims at its subject to within a quarter of the subject's size
            aim = 0.25 * np.sqrt(m.sum() / np.pi) / intrinsics[n].fx
            found.append(fixation_cue(c2w[near], near.index(n), lambda X, n=n, m=m: on_mask(X, c2w[n], intrinsics[n], m),
                                         aim))
            found.append(contact_cue(m, depths[n]))
            found.append(field_cue(m, depths[n]))
            cues[n] = plausible([c for c in found if c is not None], background_depth(m, depths[n]))
        first = {n: combine(cues[n]) for n in present}
        d = np.array([first[n].depth if first[n] else np.nan for n in present])
        s = np.array([first[n].spread if first[n] else np.nan for n in present])
        sizes = np.array([np.sqrt((labels[n] == k).sum()) for n in present])
        for n, size_cue in zip(present, size_cues(d, s, sizes)):
            if size_cue is not None:
                cues[n].append(size_cue)
        combined = {n: combine(cues[n]) for n in present}
        d = np.array([combined[n].depth if combined[n] else np.nan for n in present])
        s = np.array([combined[n].spread if combined[n] else np.nan for n in present])
        smoothed = smooth(d, s, cfg.smooth_window)
        for i, n in enumerate(present):
            out[n][k] = {"cues": [c.to_json() for c in cues[n]], "depth": float(smoothed[i]),
                         "spread": float(s[i]), "cue": combined[n].name if combined[n] else None,
                         "area": int((labels[n] == k).sum()), "centroid_px": cent[n].tolist()}
    return out


def project(X: np.ndarray, c2w: np.ndarray, intr: Intrinsics) -> np.ndarray | None:
    """World point X [3] -> its pixel (u, v) in camera c2w [4, 4] (OpenGL; pixel centres at +0.5), None behind
    it."""
    p = (X - c2w[:3, 3]) @ c2w[:3, :3]
    if p[2] >= 0:
        return None
    return np.array([intr.fx * p[0] / -p[2] + intr.cx, intr.fy * -p[1] / -p[2] + intr.cy])


def on_mask(X: np.ndarray, c2w: np.ndarray, intr: Intrinsics, mask: np.ndarray) -> bool:
    """Whether world point X [3] projects inside mask [H, W] of camera c2w."""
    uv = project(X, c2w, intr)
    if uv is None:
        return False
    x, y = int(np.floor(uv[0])), int(np.floor(uv[1]))
    return 0 <= x < mask.shape[1] and 0 <= y < mask.shape[0] and bool(mask[y, x])
