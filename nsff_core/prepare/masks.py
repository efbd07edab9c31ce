"""Motion masks: pixels whose optical flow no static scene point could produce.

Per neighbour j of frame i, the union of three tests, each only where the flow i -> j is consistent:
- epipolar distance: a static point's match lies on its epipolar line (design note: > 1 px is motion).
  It cannot see motion along the epipolar line, e.g. a subject moving in the direction the camera moves;
- rigid-flow residual against the depth prior: once poses and a depth prior of the static scene exist, a
  static pixel's flow is predicted; a measured flow far from it is motion (catches motion along epipolar
  lines, such as a subject the camera follows, whose flow is near zero);
- three-view residual: the depth that explains the flow to the other neighbour predicts the flow to j; a
  static point's two flows agree with one depth, a mover's seldom do. Needs no depth prior, so it holds at
  depth edges and thin structures, where an interpolated prior is wrong.
A pixel is moving when every neighbour whose flow is consistent there says so: one pair's flow error (thin
leaves, reflections, large displacements on real footage) then no longer marks a static pixel.
Before SfM only the first test is available, with a fundamental matrix fitted to the flow by RANSAC.
"""
from __future__ import annotations

import cv2
import numpy as np

from nsff_core.cameras import pixel_grid, world_to_camera_cv
from nsff_core.images import grow_mask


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
    return grow_mask(m, dilate_px)


def depth_from_flow(flow: np.ndarray, c2w_i: np.ndarray, c2w_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray
                    ) -> np.ndarray:
    """View-axis depth [H, W] in camera i of the static point that best explains each match x + flow(x) in camera j
    (least squares over both image coordinates); <= 0 or inf where no point in front of camera i does."""
    h, w = flow.shape[:2]
    ones = np.ones((h, w, 1))
    r = np.concatenate([pixel_grid(w, h), ones], -1) @ np.linalg.inv(K_i).T  # ray in camera i, z = 1 (OpenCV)
    y = np.concatenate([pixel_grid(w, h) + flow, ones], -1) @ np.linalg.inv(K_j).T  # match in camera j, z = 1
    rel = world_to_camera_cv(c2w_j) @ np.linalg.inv(world_to_camera_cv(c2w_i))
    Rr = r @ rel[:3, :3].T
    # the point z R r + t in camera j projects onto y: (z Rr + t)_xy = y_xy (z Rr + t)_z, linear in z
    a = Rr[..., :2] - y[..., :2] * Rr[..., 2:3]
    b = rel[:2, 3] - y[..., :2] * rel[2, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return -np.sum(a * b, -1) / np.sum(a * a, -1)


def flow_residual(flow: np.ndarray, predicted: np.ndarray, residual_px: float, residual_rel: float) -> np.ndarray:
    """Measured flow [H, W, 2] far from the predicted one [H, W, 2]: bool [H, W]. The threshold residual_px +
    residual_rel * |predicted| grows with parallax (depth errors do); no evidence where nothing is predicted."""
    ok = np.isfinite(predicted).all(axis=-1)
    res = np.linalg.norm(flow - np.where(ok[..., None], predicted, flow), axis=-1)
    return ok & (res > residual_px + residual_rel * np.linalg.norm(np.nan_to_num(predicted), axis=-1))


def motion_evidence(flow: np.ndarray, valid: np.ndarray, F: np.ndarray | None, predicted: list[np.ndarray],
                    epipolar_px: float, residual_px: float, residual_rel: float) -> np.ndarray:
    """Raw per-pixel motion evidence [H, W] bool from one flow field (only where the flow is consistent).

    predicted: rigid flows [H, W, 2] the same pair would have if the pixel were static (from the depth prior,
    from the other neighbour's flow), empty before poses exist.
    """
    moving = np.zeros(flow.shape[:2], bool)
    if F is not None:
        d = epipolar_distance(flow, F)
        # Real footage (compression, rolling shutter, blur) has a noise floor well above 1 px: scale the
        # threshold with the typical distance of the (mostly static) consistent pixels.
        typical = float(np.median(d[valid])) if valid.any() else 0.0
        moving |= d > max(epipolar_px, 4.0 * typical)
    for p in predicted:
        moving |= flow_residual(flow, p, residual_px, residual_rel)
    return moving & valid


def agreed_motion(evidence: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Moving [H, W] where every neighbour's consistent flow says so: evidence is (moving, valid) per neighbour."""
    seen, agree = np.zeros(evidence[0][0].shape, bool), np.ones(evidence[0][0].shape, bool)
    for m, v in evidence:
        seen |= v
        agree &= m | ~v
    return seen & agree


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
