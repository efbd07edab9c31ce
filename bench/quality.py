"""Held-out quality after a wall-clock training budget, per preset, on the synthetic scene.

    .venv/bin/python bench/quality.py [--presets rfct-cpu] [--minutes 10] [--set key=value ...]

Trains each preset on the sharp synthetic scene (256x144, 36 frames, known poses) for the given minutes
on this machine, then prints PSNR / SSIM / LPIPS on the held-out views and on the frozen-time orbit, the
static-only PSNR against the set without its movers, the steps reached and the render time of one frame.
Runs are kept under bench/out/quality/ (a new folder per run).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import OUT, SYNTHETIC_RUN, evaluate_sets, print_table, synthetic_scenes  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="rfct-cpu")
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--set", action="append", default=[], help="override for every preset")
    p.add_argument("--device", default="auto")
    a = p.parse_args()

    import torch

    from nsff_core.config import apply_overrides, preset
    from nsff_core.novel_views import load_trained_model, render_view
    from nsff_core.trainer import Trainer

    scenes = synthetic_scenes()
    cap = scenes["capture"]
    rows = []
    for name in a.presets.split(","):
        run = OUT / "quality" / f"{name}_{a.minutes:g}min_{time.strftime('%Y%m%d-%H%M%S')}"  # never reused
        cfg = apply_overrides(preset(name), SYNTHETIC_RUN + a.set)
        t0 = time.perf_counter()
        result = Trainer(scenes["sharp"], run, cfg, device=a.device).train(minutes=a.minutes)
        train_s = time.perf_counter() - t0
        model = load_trained_model(run, a.device)
        row = {"preset": name, "steps": result.step, "train_s": round(train_s, 1), "overrides": a.set}
        row.update(evaluate_sets(model, cap))
        meta = model.meta
        t0 = time.perf_counter()
        with torch.no_grad():
            render_view(model, meta.world_cameras()[0], meta.intrinsics, float(meta.times[0]))
        row["render_s_per_frame"] = round(time.perf_counter() - t0, 2)
        rows.append(row)
        (run / "quality.json").write_text(json.dumps(row, indent=1))

    print(f"synthetic 256x144, 36 frames (sharp, known poses); {a.minutes:g} min training per preset on "
          f"{platform.processor() or platform.machine()} ({torch.get_num_threads()} threads), device {a.device}")
    print_table(["preset", "steps"], "render s/frame", [([r["preset"], r["steps"]], r, str(r["render_s_per_frame"]))
                                                          for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
