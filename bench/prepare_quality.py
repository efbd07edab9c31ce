"""Prepare-stage figures on the synthetic clip, LLFF fern and the two real clips; prints one table.

    .venv/bin/python bench/prepare_quality.py [--skip-real]

Synthetic: poses vs ground truth (after a similarity), flow EPE, depth-prior correlation, mask IoU.
Fern: estimated poses vs poses_bounds.npy. Clips: registered frames and wall time at 288p, 48 frames.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nsff_core.pose_eval import pose_errors  # noqa: E402
from nsff_core.prepare.options import FrameSelection  # noqa: E402
from nsff_core.prepare.known_poses import llff_to_opengl  # noqa: E402
from nsff_core.prepare.pipeline import PrepareOptions, prepare  # noqa: E402
from nsff_core.prepare.quality import against_synthetic, scene_poses  # noqa: E402
from nsff_core.synthetic import SyntheticConfig, generate  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-real", action="store_true")
    args = ap.parse_args()
    rows = {}
    print(f"machine: {platform.processor() or platform.machine()}, CPU only")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        generate(tmp / "syn", SyntheticConfig())
        t = time.perf_counter()
        prepare(tmp / "syn" / "clip.mp4", tmp / "syn_scene", PrepareOptions())
        rows["synthetic clip (video only)"] = {**against_synthetic(tmp / "syn_scene", tmp / "syn"),
                                               "seconds": time.perf_counter() - t}
        t = time.perf_counter()
        prepare(tmp / "syn" / "train", tmp / "syn_known", PrepareOptions())
        rows["synthetic (known poses)"] = {**against_synthetic(tmp / "syn_known", tmp / "syn"),
                                           "seconds": time.perf_counter() - t}
        if not args.skip_real and (DATA / "fern_llff").exists():
            t = time.perf_counter()
            rep = prepare(DATA / "fern_llff" / "images_8", tmp / "fern", PrepareOptions())
            est, frames = scene_poses(tmp / "fern")
            ref, _, _ = llff_to_opengl(np.load(DATA / "fern_llff" / "poses_bounds.npy"))
            rows["fern (photos, SfM)"] = {**pose_errors(est, ref[[f["frame_index"] for f in frames]]),
                                          "registered_fraction": rep["poses"]["registered_fraction"],
                                          "seconds": time.perf_counter() - t}
            for clip in ("skate.mp4", "backpack.mp4"):
                t = time.perf_counter()
                rep = prepare(DATA / "clips" / clip, tmp / clip, PrepareOptions(selection=FrameSelection(max_frames=48)))
                rows[clip + " (288p, 48 frames)"] = {"registered_fraction": rep["poses"]["registered_fraction"],
                                                     "registered": rep["poses"]["registered"],
                                                     "reproj_px": rep["poses"]["mean_reprojection_error_px"],
                                                     "masked_fraction": rep["motion_masks"]["masked_fraction"],
                                                     "seconds": time.perf_counter() - t}
    keys = ["registered_fraction", "rotation_deg_mean", "centre_rel_mean", "flow_epe_px", "depth_disparity_corr",
            "mask_iou", "seconds"]
    print("| data | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(f"{r[k]:.4g}" if k in r else "-" for k in keys) + " |")
    print(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
