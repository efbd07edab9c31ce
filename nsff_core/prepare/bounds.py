"""Near/far bounds and the scene normalisation NSFF's NDC rays expect (LLFF conventions)."""
from __future__ import annotations

import numpy as np

from nsff_core.cameras import look_at


def depth_bounds(depths: np.ndarray, lo: float = 5.0, hi: float = 95.0) -> tuple[float, float]:
    """(near, far) of one frame: the 5th and 95th percentiles of its sparse point depths [n]."""
    d = depths[np.isfinite(depths) & (depths > 0)]
    return float(np.percentile(d, lo)), float(np.percentile(d, hi))


def average_pose(c2w: np.ndarray) -> np.ndarray:
    """The mean camera of c2w [N, 4, 4] (OpenGL): mean centre, mean viewing and up axes, orthonormalised."""
    center = c2w[:, :3, 3].mean(0)
    return look_at(center, center - c2w[:, :3, 2].sum(0), up=c2w[:, :3, 1].sum(0))


def normalization(c2w: np.ndarray, near: float) -> dict:
    """Recentre on the average pose and scale so the nearest bound lands at 1/0.9 (design note section 1).

    The normalised pose of a camera is inv(average) @ c2w with its translation multiplied by `scale`.
    """
    return {"average_pose": average_pose(c2w).tolist(), "scale": 1.0 / (0.9 * near)}


def normalize_poses(c2w: np.ndarray, norm: dict) -> np.ndarray:
    """Apply a `normalization` to c2w [N, 4, 4]."""
    out = np.linalg.inv(np.asarray(norm["average_pose"])) @ c2w
    out[:, :3, 3] *= norm["scale"]
    return out
