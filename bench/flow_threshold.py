"""How large is the dynamic field's own scene flow on static and on moving pixels? Picks F_thr for L_dy.

    .venv/bin/python bench/flow_threshold.py RUN [--capture bench/out/synthetic_256x144_36]

For every training frame of RUN (a run on the synthetic scene), renders the per-ray flow magnitude
max(|f_prev|, |f_post|) (NDC units) as the dynamic-weight average along the ray, splits the pixels by the
ground-truth dynamic mask, and prints percentiles of both. A good F_thr lies above most static pixels and
below most moving ones.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run")
    p.add_argument("--capture", default=str(Path(__file__).resolve().parent / "out" / "synthetic_256x144_36"))
    a = p.parse_args()
    import torch

    from nsff_core import rendering as vr
    from nsff_core.novel_views import load_trained_model
    from nsff_core.rays import pixel_centres

    model = load_trained_model(a.run)
    meta, intr = model.meta, model.meta.intrinsics
    static, moving = [], []
    uv = pixel_centres(intr.width, intr.height, "cpu")
    for i in range(len(meta.names)):
        gt = np.load(Path(a.capture) / "train" / "gt" / f"{i:05d}.npz")["dynamic"].reshape(-1)
        mags = []
        with torch.no_grad():
            for k in range(0, uv.shape[0], 4096):
                rays = model.ndc_rays(model.c2w[i], uv[k:k + 4096], intr.fx, intr.fy, intr.cx, intr.cy)
                rs = model.sample_rays(rays, model.field_times[i], perturb=False)
                w = vr.composite(rs.alpha_dynamic, rs.dynamic.rgb)[1]
                mag = torch.maximum(rs.dynamic.flow_fwd.norm(dim=-1), rs.dynamic.flow_bwd.norm(dim=-1))
                mags.append((w * mag).sum(-1) / w.sum(-1).clamp_min(1e-6))
        m = torch.cat(mags).numpy()
        static.append(m[~gt])
        moving.append(m[gt])
    static, moving = np.concatenate(static), np.concatenate(moving)
    q = [5, 25, 50, 75, 95]
    print(f"run {a.run}: per-ray scene-flow magnitude max(|f_prev|, |f_post|), NDC units")
    print("| pixels | " + " | ".join(f"p{v}" for v in q) + " |")
    print("|---|" + "---|" * len(q))
    for name, arr in (("static (gt)", static), ("moving (gt)", moving)):
        print(f"| {name} | " + " | ".join(f"{np.percentile(arr, v):.4f}" for v in q) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
