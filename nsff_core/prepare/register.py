"""Frames COLMAP left out, registered by tracking the model's points with optical flow.

On panning, low-parallax or blurred footage SIFT finds too few matches and the incremental mapper places
only part of the clip. Dense flow between consecutive frames still follows the static background: each
registered frame's points are carried along the flow into its unregistered neighbour, whose pose then
follows from those 2D-3D matches (PnP with RANSAC, refined), and the newly placed frame triangulates fresh
static points from its flow to a registered frame a few frames away, so a camera that pans off the mapped
part keeps points in view. Frames are placed outwards from the mapped ones, nearest first, in pinhole
(undistorted) images.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from nsff_core.cameras import opencv_to_opengl, project, world_to_camera_cv
from nsff_core.prepare.depth import triangulate_flow
from nsff_core.prepare.flow import FlowEstimator

MIN_MATCHES = 30  # 2D-3D matches a frame needs to be placed (after RANSAC)
MAX_ERROR_PX = 1.0  # mean reprojection error of the inliers a placed frame may have
BASELINE_FRAMES = 3  # the partner a placed frame triangulates new points with, frames away
FRESH_BELOW = 400  # tracked points under which a placed frame triangulates fresh ones (fewer new points, less drift)


@dataclass
class Registration:
    """Poses by frame index (OpenGL c2w [4, 4]) and each frame's observed points: (uv [n, 2], point index [n])."""

    c2w: dict[int, np.ndarray]
    points: np.ndarray  # [P, 3]
    colors: np.ndarray  # [P, 3] uint8
    observations: dict[int, tuple[np.ndarray, np.ndarray]]
    # frame -> {"from", "matches", "inliers", "error_px", "placed", "new_points"}: how flow tracking did
    by_flow: dict[int, dict] = field(default_factory=dict)


def carry(uv: np.ndarray, flow: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels uv [n, 2] moved along `flow` [H, W, 2] (bilinear): (uv' [n, 2], kept [n] bool, consistent and in view)."""
    h, w = valid.shape
    x = uv.astype(np.float32).reshape(-1, 1, 2) - 0.5  # OpenCV samples at integer centres
    f = cv2.remap(flow.astype(np.float32), x[..., 0], x[..., 1], cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE).reshape(-1, 2)
    cols = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
    rows = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
    out = uv + f
    inside = (out[:, 0] >= 0) & (out[:, 0] < w) & (out[:, 1] >= 0) & (out[:, 1] < h)
    return out, valid[rows, cols] & inside


def place(points: np.ndarray, uv: np.ndarray, K: np.ndarray, guess_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera pose from 2D-3D matches (points [n, 3], uv [n, 2], pinhole K): (OpenGL c2w [4, 4], inlier mask [n]);
    RANSAC (2 px) started from `guess_c2w`, then Levenberg-Marquardt on the inliers."""
    w2c = world_to_camera_cv(guess_c2w)
    rvec, tvec = cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inl = cv2.solvePnPRansac(points.astype(np.float64), uv.astype(np.float64), K, None, rvec, tvec,
                                             useExtrinsicGuess=True, iterationsCount=300, reprojectionError=2.0,
                                             confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    mask = np.zeros(len(points), bool)
    if not ok or inl is None:
        return guess_c2w, mask
    mask[inl.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(points[mask].astype(np.float64), uv[mask].astype(np.float64), K, None, rvec, tvec)
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return opencv_to_opengl(np.linalg.inv(w2c)), mask


def register_by_flow(images: list[np.ndarray], reg: Registration, K: np.ndarray, est: FlowEstimator,
                     progress=lambda frac, msg="": None) -> Registration:
    """Place the frames of `images` (pinhole, K [3, 3]) that `reg` lacks, outwards from the registered ones;
    a frame whose tracked points do not give a pose within MAX_ERROR_PX stays out, and so does everything past
    it on that side. Returns `reg`, extended in place."""
    n = len(images)
    stuck: set[int] = set()
    while True:
        todo = [u for u in range(n) if u not in reg.c2w and u not in stuck
                and (u - 1 in reg.c2w or u + 1 in reg.c2w)]
        if not todo:
            break
        for u in todo:
            r = u - 1 if u - 1 in reg.c2w else u + 1
            uv_r, idx = reg.observations[r]
            pair = est.pair(images[u], images[r])  # each pair is needed once: not kept
            uv_u, kept = carry(uv_r, pair.bwd, pair.bwd_valid)
            info = {"from": r, "matches": int(kept.sum())}
            if kept.sum() < MIN_MATCHES:
                stuck.add(u)
                reg.by_flow[u] = {**info, "placed": False}
                continue
            c2w, inl = place(reg.points[idx[kept]], uv_u[kept], K, reg.c2w[r])
            err = _reprojection_error(reg.points[idx[kept]][inl], uv_u[kept][inl], c2w, K)
            info.update(inliers=int(inl.sum()), error_px=round(err, 3))
            if inl.sum() < MIN_MATCHES or not err < MAX_ERROR_PX:
                stuck.add(u)
                reg.by_flow[u] = {**info, "placed": False}
                continue
            reg.c2w[u] = c2w
            obs_uv, obs_idx = uv_u[kept][inl], idx[kept][inl]
            # fresh points from a partner a few frames back towards the mapped part (a wider baseline than r)
            partner = u + BASELINE_FRAMES * (1 if r > u else -1)
            partner = partner if partner in reg.c2w else r
            X, uv_new = np.zeros((0, 3)), np.zeros((0, 2))
            if inl.sum() < FRESH_BELOW:
                if partner != r:
                    pair = est.pair(images[u], images[partner])
                X, uv_new = triangulate_flow(pair.fwd, pair.fwd_valid, c2w, reg.c2w[partner], K, K)
            if len(X):
                px = np.clip(uv_new.astype(int), 0, [images[u].shape[1] - 1, images[u].shape[0] - 1])
                obs_uv = np.concatenate([obs_uv, uv_new])
                obs_idx = np.concatenate([obs_idx, len(reg.points) + np.arange(len(X))])
                reg.points = np.concatenate([reg.points, X])
                reg.colors = np.concatenate([reg.colors, images[u][px[:, 1], px[:, 0]]])
            reg.observations[u] = (obs_uv, obs_idx)
            reg.by_flow[u] = {**info, "placed": True, "new_points": int(len(X))}
            progress(len(reg.c2w) / n, f"frame {u} placed by flow tracking: {len(reg.c2w)} of {n} frames placed")
    return reg


def _reprojection_error(points: np.ndarray, uv: np.ndarray, c2w: np.ndarray, K: np.ndarray) -> float:
    if not len(points):
        return float("inf")
    proj, z = project(points, c2w, K)
    return float(np.mean(np.linalg.norm(proj - uv, axis=1))) if (z > 0).all() else float("inf")
