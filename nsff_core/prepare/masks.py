"""Motion masks: pixels whose optical flow no static scene point could produce.

Two tests, united, then cleaned and dilated:
- epipolar distance: a static point's match lies on its epipolar line (design note: > 1 px is motion).
  It cannot see motion along the epipolar line, e.g. a subject moving in the direction the camera moves;
- rigid-flow residual: once poses and a depth prior of the static scene exist, a static pixel's flow is
  predicted exactly; a measured flow far from it is motion (catches motion along epipolar lines).
Before SfM only the first test is available, with a fundamental matrix fitted to the flow by RANSAC.
"""
from __future__ import annotations

import cv2
import numpy as np

from nsff_core.cameras import pixel_grid, world_to_camera_cv


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def fundamental_from_poses(c2w_i: np.ndarray, c2w_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray) -> np.ndarray:
    """F [3, 3] with x_j^T F x_i = 0 for pixels (homogeneous) of one static point; c2w are OpenGL [4, 4]."""
    wi, wj = world_to_camera_cv(c2w_i), world_to_camera_cv(c2w_j)
    R = wj[:3, :3] @ wi[:3, :3].T
    t = wj[:3, 3] - R @ wi[:3, 3]
    return np.linalg.inv(K_j).T @ _skew(t) @ R @ np.linalg.inv(K_i)


def fundamental_from_flow(flow: np.ndarray, valid: np.ndarray, step: int = 4) -> np.ndarray | None:
    """F fitted by RANSAC (1 px) to flow matches on a grid of valid pixels; None when degenerate."""
    h, w = flow.shape[:2]
    grid = pixel_grid(w, h)[::step, ::step].reshape(-1, 2)
    f = flow[::step, ::step].reshape(-1, 2)
    ok = valid[::step, ::step].reshape(-1)
    if ok.sum() < 16:
        return None
    F, inl = cv2.findFundamentalMat(grid[ok], grid[ok] + f[ok], cv2.FM_RANSAC, 1.0, 0.999)
    if F is None or F.shape != (3, 3):
        return None
    return F


def epipolar_distance(flow: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Distance in pixels [H, W] of each match x + flow(x) from its epipolar line F x."""
    h, w = flow.shape[:2]
    x = np.concatenate([pixel_grid(w, h), np.ones((h, w, 1))], axis=-1)
    y = np.concatenate([pixel_grid(w, h) + flow, np.ones((h, w, 1))], axis=-1)
    line = x @ F.T
    return np.abs(np.sum(line * y, axis=-1)) / np.maximum(np.linalg.norm(line[..., :2], axis=-1), 1e-12)


def rigid_flow(depth: np.ndarray, c2w_i: np.ndarray, c2w_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray) -> np.ndarray:
    """Flow [H, W, 2] from camera i to j of a static scene whose view-axis depth in camera i is `depth` [H, W]."""
    h, w = depth.shape
    uv1 = np.concatenate([pixel_grid(w, h), np.ones((h, w, 1))], axis=-1)
    cam = (uv1 @ np.linalg.inv(K_i).T) * depth[..., None]
    wi, wj = world_to_camera_cv(c2w_i), world_to_camera_cv(c2w_j)
    rel = wj @ np.linalg.inv(wi)
    cj = cam @ rel[:3, :3].T + rel[:3, 3]
    pj = cj @ K_j.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pj[..., :2] / pj[..., 2:3]
    return (uv - pixel_grid(w, h)).astype(np.float32)


def clean_mask(raw: np.ndarray, dilate_px: int) -> np.ndarray:
    """Remove speckle (opening, 3x3), fill small holes (closing), then grow by `dilate_px`: bool [H, W]."""
    k3 = np.ones((3, 3), np.uint8)
    m = cv2.morphologyEx(raw.astype(np.uint8), cv2.MORPH_OPEN, k3)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    if dilate_px > 0:
        m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1)))
    return m.astype(bool)


def motion_evidence(flow: np.ndarray, valid: np.ndarray, F: np.ndarray | None, predicted: np.ndarray | None,
                    epipolar_px: float, residual_px: float, residual_rel: float) -> np.ndarray:
    """Raw per-pixel motion evidence [H, W] bool from one flow field (only where the flow is consistent).

    predicted: the rigid flow of the static scene for the same pair, or None before poses exist.
    A residual counts when it exceeds residual_px + residual_rel * |predicted| (depth-prior error scales
    with parallax).
    """
    moving = np.zeros(flow.shape[:2], bool)
    if F is not None:
        d = epipolar_distance(flow, F)
        # Real footage (compression, rolling shutter, blur) has a noise floor well above 1 px: scale the
        # threshold with the typical distance of the (mostly static) consistent pixels.
        typical = float(np.median(d[valid])) if valid.any() else 0.0
        moving |= d > max(epipolar_px, 4.0 * typical)
    if predicted is not None:
        ok = np.isfinite(predicted).all(axis=-1)
        res = np.linalg.norm(flow - np.where(ok[..., None], predicted, flow), axis=-1)
        moving |= ok & (res > residual_px + residual_rel * np.linalg.norm(np.nan_to_num(predicted), axis=-1))
    return moving & valid


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
