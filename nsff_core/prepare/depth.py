"""Depth prior for every pixel of every frame (the L_z target of NSFF, compared scale-and-shift free).

Classical path (no weights): sparse depths of static 3D points seen by the frame (COLMAP's points, or
points triangulated from flow with known poses), interpolated in disparity over the image.
Learned path: a monocular depth model from the local model store (`depth_models`: a Hugging Face folder, or a
TorchScript file, MiDaS-style: input [1, 3, H, W] RGB in [0, 1], output relative inverse depth [1, 1, h, w] or
[1, h, w]), aligned in scale and shift to the sparse points' disparity (robustly, per frame) where there are
enough of them.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

from nsff_core.cameras import pixel_grid, project, world_to_camera_cv
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.masks import fundamental_from_poses, epipolar_distance


def densify(uv: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    """Sparse depths z [n] at pixels uv [n, 2] -> dense depth [H, W] (linear in disparity, nearest outside)."""
    keep = (z > 0) & np.isfinite(z)
    uv, disp = uv[keep], 1.0 / z[keep]
    if len(disp) < 3:
        raise PrepareError("depth", "too_few_points", f"only {len(disp)} 3D points fall in a frame",
                           "the frame has too little texture or overlap; try more frames or a higher resolution")
    grid = pixel_grid(width, height).reshape(-1, 2)
    try:
        dense = LinearNDInterpolator(uv, disp)(grid)
    except Exception:  # collinear points: no triangulation
        dense = np.full(len(grid), np.nan)
    holes = ~np.isfinite(dense)
    if holes.any():
        dense[holes] = NearestNDInterpolator(uv, disp)(grid[holes])
    dense = cv2.medianBlur(dense.reshape(height, width).astype(np.float32), 5)
    return 1.0 / np.maximum(dense, 1e-6)


def triangulate_flow(flow, valid, c2w_i, c2w_j, K_i, K_j, step: int = 4, max_reproj_px: float = 1.0,
                     min_angle_deg: float = 0.5, epipolar_px: float = 1.0):
    """Triangulate static flow matches between two posed frames: world points [n, 3] and their pixels in i.

    Matches must be consistent, within `epipolar_px` of their epipolar line (static), reproject within
    `max_reproj_px` in both views, and see the point under at least `min_angle_deg`.
    """
    h, w = flow.shape[:2]
    F = fundamental_from_poses(c2w_i, c2w_j, K_i, K_j)
    ok = valid & (epipolar_distance(flow, F) < epipolar_px)
    sel = np.zeros_like(ok)
    sel[step // 2::step, step // 2::step] = True
    ok &= sel
    xi = pixel_grid(w, h)[ok]
    xj = xi + flow[ok]
    if len(xi) < 8:
        return np.zeros((0, 3)), np.zeros((0, 2))
    wi, wj = world_to_camera_cv(c2w_i), world_to_camera_cv(c2w_j)
    X = cv2.triangulatePoints(K_i @ wi[:3], K_j @ wj[:3], xi.T, xj.T)
    X = (X[:3] / X[3]).T
    uv_i, z_i = project(X, c2w_i, K_i)
    uv_j, z_j = project(X, c2w_j, K_j)
    ci, cj = c2w_i[:3, 3], c2w_j[:3, 3]
    a, b = X - ci, X - cj
    cosang = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    good = ((z_i > 0) & (z_j > 0) & (np.linalg.norm(uv_i - xi, axis=1) < max_reproj_px)
            & (np.linalg.norm(uv_j - xj, axis=1) < max_reproj_px) & (angle > min_angle_deg))
    return X[good], xi[good]


def align_scale_shift(pred: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Least-squares (s, b) minimising |s * pred + b - target|^2 over 1-D arrays."""
    A = np.stack([pred, np.ones_like(pred)], axis=1)
    (s, b), *_ = np.linalg.lstsq(A, target, rcond=None)
    return float(s), float(b)


def robust_scale_shift(pred: np.ndarray, target: np.ndarray, cut: float = 3.0, rounds: int = 3
                       ) -> tuple[float, float]:
    """`align_scale_shift` over the inliers: fitted again `rounds` times without the points whose residual
    exceeds `cut` robust standard deviations (1.4826 x the median absolute residual): a monocular prior's errors
    at edges and the odd mismatched SfM point must not tilt a whole frame's disparity."""
    keep = np.ones(len(pred), bool)
    s, b = align_scale_shift(pred, target)
    for _ in range(rounds):
        r = np.abs(s * pred + b - target)
        sigma = 1.4826 * float(np.median(r[keep]))
        new = r <= cut * max(sigma, 1e-12)
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
        s, b = align_scale_shift(pred[keep], target[keep])
    return s, b


def aligned_correlation(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Pearson correlation between pred and gt after scale-shift alignment (alignment leaves it unchanged
    for positive scale; reported signed so an inverted prior shows as negative)."""
    p, g = (pred.ravel(), gt.ravel()) if mask is None else (pred[mask], gt[mask])
    s, b = align_scale_shift(p, g)
    return float(np.corrcoef(s * p + b, g)[0, 1] * np.sign(s))


class MonocularDepth:
    """A local TorchScript monocular depth model (interface in the module docstring)."""

    def __init__(self, weights: str | Path, device: str = "cpu"):
        import torch

        path = Path(weights)
        if not path.is_file():
            raise PrepareError("depth", "weights_missing", f"depth weights {path} do not exist",
                               "pass the path of a TorchScript depth model, or leave --depth-model out")
        try:
            self._model = torch.jit.load(str(path), map_location=device).eval()
        except Exception as e:
            raise PrepareError("depth", "weights_unreadable", f"{path.name} is not a TorchScript model ({e})",
                               "export the network with torch.jit.script or torch.jit.trace") from e
        self._torch, self._device, self.name = torch, device, f"torchscript:{path.name}"

    def disparity(self, img: np.ndarray) -> np.ndarray:
        """RGB uint8 [H, W, 3] -> relative inverse depth [H, W] float32."""
        torch = self._torch
        x = torch.from_numpy(img).permute(2, 0, 1)[None].float().div(255).to(self._device)
        with torch.no_grad():
            out = self._model(x)
        out = out.reshape(-1, *out.shape[-2:])[0].cpu().numpy().astype(np.float32)
        return cv2.resize(out, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)


def monocular_depth(model, img: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Depth [H, W] from a model's disparity (`.disparity(img)`: a TorchScript file, a Hugging Face folder,
    `depth_models`), scaled and shifted onto the frame's static points' disparity (robustly, per frame: a
    monocular network's scale and shift change from frame to frame). Inside the motion masks the model's depth
    stays: it is what the prior is for."""
    disp = model.disparity(img)
    if len(z) >= 10:
        cols = np.clip(uv[:, 0].astype(int), 0, img.shape[1] - 1)
        rows = np.clip(uv[:, 1].astype(int), 0, img.shape[0] - 1)
        s, b = robust_scale_shift(disp[rows, cols], 1.0 / z)
        disp = s * disp + b
    else:  # no metric anchor: keep the relative disparity, normalised to [0.1, 1]
        disp = 0.1 + 0.9 * (disp - disp.min()) / max(float(np.ptp(disp)), 1e-6)
    return 1.0 / np.maximum(disp, 1e-6)
