"""Quality of a prepared scene against ground truth (the synthetic capture, or reference poses)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from nsff_core.files import read_json
from nsff_core.images import read_mask
from nsff_core.pose_eval import pose_errors
from nsff_core.prepare.depth import aligned_correlation
from nsff_core.prepare.flow import end_point_error
from nsff_core.prepare.masks import iou


def scene_poses(scene: str | Path) -> tuple[np.ndarray, list[dict]]:
    """c2w [N, 4, 4] and the frame entries of a prepared scene's transforms.json."""
    frames = read_json(Path(scene) / "transforms.json")["frames"]
    return np.array([f["transform_matrix"] for f in frames]), frames


def against_synthetic(scene: str | Path, synthetic: str | Path) -> dict:
    """Poses, flow, depth prior, motion masks and subject silhouettes of `scene` (prepared from the synthetic
    clip) vs ground truth (the movers' masks).

    Frames are matched by source frame index. Flow EPE is over pixels the scene marks consistent; depth
    correlation is Pearson after scale-shift alignment of the prior's disparity to the true disparity, where the
    prior has a depth.
    """
    scene, synthetic = Path(scene), Path(synthetic)
    est, frames = scene_poses(scene)
    gt_all = read_json(synthetic / "train" / "transforms.json")["frames"]
    idx = [f["frame_index"] for f in frames]
    gt = np.array([gt_all[i]["transform_matrix"] for i in idx])
    out = {"registered_fraction": len(idx) / len(gt_all), **pose_errors(est, gt)}
    epe, corr, ious, subject = [], [], [], []
    for k, (f, i) in enumerate(zip(frames, idx)):
        g = np.load(synthetic / "train" / "gt" / f"{i:05d}.npz")
        fl = np.load(scene / f["flow_path"])
        if k + 1 < len(frames) and idx[k + 1] == i + 1:
            epe.append(end_point_error(fl["flow_fwd"].astype(np.float32), g["flow_fwd"], fl["fwd_valid"]))
        d = np.load(scene / f["depth_file_path"])
        known = np.isfinite(d)  # the classical prior leaves the movers out
        corr.append(aligned_correlation(1.0 / d, 1.0 / g["depth"], known))
        ious.append(iou(read_mask(scene / f["mask_path"]), g["dynamic"]))
        if f.get("subject_mask_path"):
            subject.append(iou(read_mask(scene / f["subject_mask_path"]), g["dynamic"]))
    out.update(flow_epe_px=float(np.mean(epe)), depth_disparity_corr=float(np.mean(corr)),
               mask_iou=float(np.mean(ious)), mask_iou_min=float(np.min(ious)))
    if subject:  # the subject's silhouettes, where prepare found one
        out.update(subject_iou_median=float(np.median(subject)), subject_iou_min=float(np.min(subject)))
    return out
