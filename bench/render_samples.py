"""Quality and render time of trained runs against the number of samples a ray at inference:

    .venv/bin/python bench/render_samples.py RUN [RUN ...] [--samples 8,16,32]

For each run (e.g. under bench/out/speed/) and each count it prints the mean held-out PSNR / SSIM of the
synthetic capture and the time to render one 512x288 frame (the best of 3). The fields are trained with
stratified samples, so a render may take more samples a ray than a training step (`model.render_samples`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import render_times, synthetic_scenes  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--samples", default="8,16,32", help="comma-separated sample counts")
    a = p.parse_args()

    from nsff_core.evaluation import evaluate
    from nsff_core.novel_views import load_trained_model

    capture = synthetic_scenes()["capture"]
    print("| run | step | training samples | render samples | held-out PSNR | SSIM | render 512x288 s |")
    print("|---|---|---|---|---|---|---|")
    for run in a.runs:
        model = load_trained_model(run)
        for n in (int(v) for v in a.samples.split(",")):
            model.cfg.render_samples = n
            m = evaluate(model, capture / "held_out" / "transforms.json")["mean"]
            times = render_times(model, 3)
            print(f"| {run.name} | {model.step} | {model.cfg.samples} | {n} | {m['psnr']:.2f} | {m['ssim']:.3f} | "
                  f"{min(times):.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
