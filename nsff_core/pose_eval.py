"""Camera-pose accuracy against a reference: similarity alignment, rotation and centre errors."""
from __future__ import annotations

import numpy as np


def align_similarity(c2w_est: np.ndarray, c2w_ref: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) taking estimated cameras [N, 4, 4] onto reference ones.

    The rotation is the chordal mean of R_ref_i R_est_i^T (orientations pin it down even when the camera
    centres lie nearly on a line, where a centres-only fit tilts with their noise); scale and translation
    are then the least-squares fit of the centres.
    """
    M = np.einsum("nij,nkj->ik", c2w_ref[:, :3, :3], c2w_est[:, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    ce, cr = c2w_est[:, :3, 3], c2w_ref[:, :3, 3]
    xe, xr = (ce - ce.mean(0)) @ R.T, cr - cr.mean(0)
    s = float(np.sum(xe * xr) / np.sum(xe * xe))
    return s, R, cr.mean(0) - s * R @ ce.mean(0)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices [..., 3, 3] in degrees: atan2(sin, cos), sin from the skew part.

    arccos of the trace loses half the digits near 0 (an ulp of cos is sqrt(2 eps) ~ 1e-6 deg of angle);
    atan2 keeps small angles to a relative ulp.
    """
    tr = np.trace(R, axis1=-2, axis2=-1)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.degrees(np.arctan2(np.linalg.norm(skew, axis=-1) / 2, (tr - 1) / 2))


def pose_errors(c2w_est: np.ndarray, c2w_ref: np.ndarray) -> dict:
    """Align the estimated cameras to the reference by a similarity (`align_similarity`), then compare.

    c2w_*: [N, 4, 4] in the same camera convention. Returns rotation errors (degrees) and centre errors
    relative to the reference trajectory's extent (the largest distance between two reference centres).
    """
    s, R, t = align_similarity(c2w_est, c2w_ref)
    centres = (s * (R @ c2w_est[:, :3, 3].T)).T + t
    rot = rotation_angle_deg(np.swapaxes(c2w_ref[:, :3, :3], -1, -2) @ (R @ c2w_est[:, :3, :3]))
    ref = c2w_ref[:, :3, 3]
    extent = float(np.max(np.linalg.norm(ref[:, None] - ref[None], axis=-1)))
    err = np.linalg.norm(centres - ref, axis=1) / extent
    return {"rotation_deg_mean": float(rot.mean()), "rotation_deg_max": float(rot.max()),
            "centre_rel_mean": float(err.mean()), "centre_rel_max": float(err.max()), "extent": extent,
            "scale": s, "frames": len(c2w_est)}
