"""How well a trained run separates the static scene from the movers, on the synthetic capture's held-out views:

    .venv/bin/python bench/separation.py RUN [RUN ...] [--every 3]

For each run (e.g. under bench/out/speed/) it renders every `--every`-th held-out view in `full` and `static`
mode and prints the PSNR of the full render on the pixels that show the static scene and on those that show
a mover, and the PSNR of the static-only render on the static pixels. A mover's pixels are where the held-out
image differs from the same camera's image of the set without its movers (the capture's `static/` views).
It also prints where the full render's compositing weight lies along the rays, in quarters of NDC depth
(0 is the near plane, 1 infinity): weight in the first quarter, closer than 1.33x the near bound, is mostly
haze in front of the scene.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import masked_psnr, synthetic_scenes  # noqa: E402


def weight_quarters(model, view: dict):
    """The mean blended compositing weight [4] of a view's rays in each quarter of NDC depth."""
    import torch

    from nsff_core import rendering as vr
    from nsff_core.cameras import pixel_grid
    from nsff_core.scene_data import SceneMeta

    intr = view["intrinsics"]
    c2w = torch.tensor(model.meta.normalize(view["c2w"]), dtype=torch.float32)
    uv = torch.from_numpy(pixel_grid(intr.width, intr.height).reshape(-1, 2)).float()
    with torch.no_grad():
        rays = model.ndc_rays(c2w, uv, intr.fx, intr.fy, intr.cx, intr.cy)
        rs = model.sample_rays(rays, SceneMeta.field_time(view["time"]), perturb=False, samples=model.render_samples)
        _, w_st, w_dy = vr.blended_composite(rs.alpha_static, rs.static.rgb, rs.alpha_dynamic, rs.dynamic.rgb,
                                             rs.static.blend)
        quarter = (rs.s * 4).long().clamp(max=3)
        w = w_st + w_dy
        return np.array([float(w[quarter == q].sum()) for q in range(4)]) / uv.shape[0]


def separation(run: Path, capture: Path, every: int) -> dict:
    from nsff_core.evaluation import read_views
    from nsff_core.novel_views import load_trained_model, render_view

    model = load_trained_model(run)
    views = read_views(capture / "held_out" / "transforms.json")[::every]
    empty = {v["name"]: v["image"] for v in read_views(capture / "static" / "transforms.json")}
    rows = []
    for v in views:
        moving = np.abs(v["image"] - empty[v["name"]]).max(-1) > 1e-3
        full = render_view(model, v["c2w"], v["intrinsics"], v["time"], "full")
        static = render_view(model, v["c2w"], v["intrinsics"], v["time"], "static")
        rows.append((masked_psnr(full, v["image"], ~moving), masked_psnr(full, v["image"], moving),
                     masked_psnr(static, v["image"], ~moving), moving.mean(), *weight_quarters(model, v)))
    full_static, full_moving, static_static, share, *quarters = np.mean(rows, 0)
    return {"run": run.name, "step": model.step, "full_static_px": full_static, "full_moving_px": full_moving,
            "static_only_static_px": static_static, "moving_share": share, "weight_quarters": quarters}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--every", type=int, default=3, help="every n-th held-out view")
    a = p.parse_args()
    capture = synthetic_scenes()["capture"]
    print("| run | step | full, static px | full, moving px | static-only, static px | moving share "
          "| weight by NDC depth quarter |")
    print("|---|---|---|---|---|---|---|")
    for run in a.runs:
        r = separation(run, capture, a.every)
        print(f"| {r['run']} | {r['step']} | {r['full_static_px']:.2f} | {r['full_moving_px']:.2f} | "
              f"{r['static_only_static_px']:.2f} | {r['moving_share']:.2f} | "
              f"{' / '.join(f'{q:.2f}' for q in r['weight_quarters'])} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
