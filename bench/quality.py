"""Held-out quality after a wall-clock training budget, per preset, on the synthetic scene.

    .venv/bin/python bench/quality.py [--presets rfct-cpu] [--minutes 10] [--set key=value ...]

Trains each preset on the sharp synthetic scene (256x144, 36 frames, known poses) for the given minutes
on this machine, then prints PSNR / SSIM / LPIPS on the held-out views and on the frozen-time orbit, the
static-only PSNR against the set without its movers, the steps reached and the render time of one frame.
Runs are kept under bench/out/quality/.
"""
from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import OUT, synthetic_scenes  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="rfct-cpu")
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--set", action="append", default=[], help="override for every preset")
    p.add_argument("--device", default="auto")
    a = p.parse_args()

    import torch

    from nsff_core.config import apply_overrides, preset
    from nsff_core.evaluation import evaluate
    from nsff_core.novel_views import load_trained_model, render_view
    from nsff_core.trainer import Trainer, pick_device

    scenes = synthetic_scenes()
    cap = scenes["capture"]
    rows = []
    for name in a.presets.split(","):
        run = OUT / "quality" / f"{name}_{a.minutes:g}min"
        shutil.rmtree(run, ignore_errors=True)
        cfg = apply_overrides(preset(name), a.set)
        t0 = time.perf_counter()
        result = Trainer(scenes["sharp"], run, cfg, device=a.device).train(minutes=a.minutes)
        train_s = time.perf_counter() - t0
        model = load_trained_model(run, pick_device(a.device))
        row = {"preset": name, "steps": result.step, "train_s": round(train_s, 1), "overrides": a.set}
        for key, views, mode in (("held_out", "held_out", "full"), ("orbit", "orbit", "full"),
                                 ("static", "static", "static")):
            row[key] = evaluate(model, cap / views / "transforms.json", mode)["mean"]
        meta = model.meta
        t0 = time.perf_counter()
        with torch.no_grad():
            render_view(model, meta.world_cameras()[0], meta.intrinsics, float(meta.times[0]))
        row["render_s_per_frame"] = round(time.perf_counter() - t0, 2)
        rows.append(row)
        (run / "quality.json").write_text(json.dumps(row, indent=1))

    print(f"synthetic 256x144, 36 frames (sharp, known poses); {a.minutes:g} min training per preset on "
          f"{platform.processor() or platform.machine()} ({torch.get_num_threads()} threads), device {a.device}")
    print("| preset | steps | held-out PSNR | SSIM | LPIPS | orbit PSNR | SSIM | LPIPS | static-only PSNR | render s/frame |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    f = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    for r in rows:
        h, o, s = r["held_out"], r["orbit"], r["static"]
        print(f"| {r['preset']} | {r['steps']} | {f(h['psnr'])} | {f(h['ssim'])} | {f(h['lpips'])} | {f(o['psnr'])} | "
              f"{f(o['ssim'])} | {f(o['lpips'])} | {f(s['psnr'])} | {r['render_s_per_frame']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
