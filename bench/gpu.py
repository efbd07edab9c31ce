"""The GPU figures (issue 23) in one run; called by bench/gpu.sh, which sets up the device machine.

    bench/gpu.sh [--fast-minutes 4] [--compile-minutes 1] [--paper-minutes 1.5] [--scene 512x288x48]
    bench/gpu.sh --fast-minutes 0 --compile-minutes 0 --paper-minutes 4     # the second run: rfct-paper's curve
    bench/gpu.sh --smoke            # seconds on a CPU: a tiny scene through the same code (the test suite runs it)

On the synthetic scene (known poses, sharp frames) it trains, each in its own child process (bench/speed.py's
`train_one`): rfct-fast, the same with `train.compile=true` (its compile time counted in its wall time; the
first logged step's time is mostly compiling), and rfct-paper; for each, held-out PSNR (whole frame and the
movers' pixels) at 1, 2, 4 ... minutes (marks a minute apart, the last at the end), steps/s, rays/s, peak GPU
memory, the time of a 512x288 frame at the run's samples and at 4, and the error with its step if one stopped
it. Writes OUT/gpu.json and prints one table. The default minutes (6.5 of training) and the scene (rendered
in one process a CPU core, then prepared) are meant to fit 8 minutes of a 16-core GPU machine; the 15 minutes
a device is lent leave room for the second run, rfct-paper for 4 minutes.
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import synthetic_scenes  # noqa: E402
from speed import run_child  # noqa: E402

# on a GPU a logged step waits for the device: log (and place the marks) every this many steps
GPU_LOG_EVERY = 25


def plan(a) -> list[tuple[str, str, float, list[str]]]:
    """(label, preset, minutes, overrides) of each run."""
    runs = [("rfct-fast", "rfct-fast", a.fast_minutes, [])]
    if not a.smoke:  # compiling on a CPU takes minutes; the smoke run checks the script, not inductor
        runs.append(("rfct-fast compiled", "rfct-fast", a.compile_minutes, ["train.compile=true"]))
    # the paper's sizes take 30 s and 7 GB a step on a CPU: the smoke run trains them on fewer rays
    runs.append(("rfct-paper", "rfct-paper", a.paper_minutes, ["train.rays=64", "model.samples=32"] if a.smoke else []))
    return [r for r in runs if r[2] > 0]


def table(rows: list[dict], render_size: str) -> str:
    lines = ["| run | minutes | steps | steps/s | rays/s | peak MB | held-out PSNR (movers) at the marks | "
             f"{render_size} frame s (fps) | at 4 samples | error |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r['label']} | {r['minutes']:g} | failed: see gpu.log | | | | | | | |")
            continue
        marks = "; ".join(f"{(c['wall_s'] or 0) / 60:.1f} min: {c['psnr']:.2f} ({c['psnr_moving']:.2f})"
                          for c in r["curve"])
        fps = lambda s: f"{s:.3f} ({1 / s:.1f})" if s > 0 else "-"  # noqa: E731
        err = f"step {r['error']['step']}: {r['error']['message'][:120]}" if r["error"] else "none"
        lines.append(f"| {r['label']} | {r['minutes']:g} | {r['steps']} | {r['steps_per_s']} | {r['rays_per_s']} | "
                     f"{r['peak_mb']} ({r['peak_kind']}) | {marks} | {fps(r['render_512x288_s'])} | "
                     f"{fps(r['render_512x288_s_4_samples'])} | {err} |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="where gpu.json goes ($OUT on the device machine)")
    p.add_argument("--smoke", action="store_true", help="a tiny scene for a few seconds, on whatever device is here")
    p.add_argument("--scene", default=None, help="WIDTHxHEIGHTxFRAMES (default 512x288x48; smoke 64x36x8)")
    p.add_argument("--fast-minutes", type=float, default=None, help="rfct-fast (default 4; smoke 0.1)")
    p.add_argument("--compile-minutes", type=float, default=1.0, help="rfct-fast compiled (0: skip)")
    p.add_argument("--paper-minutes", type=float, default=None, help="rfct-paper (default 1.5; smoke 0.1)")
    p.add_argument("--device", default="auto")
    a = p.parse_args()
    a.scene = a.scene or ("64x36x8" if a.smoke else "512x288x48")
    a.fast_minutes = a.fast_minutes if a.fast_minutes is not None else (0.1 if a.smoke else 4.0)
    a.paper_minutes = a.paper_minutes if a.paper_minutes is not None else (0.1 if a.smoke else 1.5)
    size = tuple(int(v) for v in a.scene.lower().split("x"))
    if len(size) != 3:
        p.error(f"--scene {a.scene!r}: give WIDTHxHEIGHTxFRAMES, e.g. 512x288x48")

    import torch

    cuda = torch.cuda.is_available() and a.device != "cpu"
    t0 = time.perf_counter()
    synthetic_scenes(*size, footage=False)  # generated and prepared once, before the children
    print(f"scene {a.scene} ready in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    render_size = "x".join(map(str, size[:2])) if a.smoke else "512x288"
    for label, name, minutes, overrides in plan(a):
        marks = max(1, math.ceil(minutes))  # one a minute, the last at the end
        r = run_child(name, minutes, marks, a.device, a.scene, overrides, GPU_LOG_EVERY if cuda else 1, render_size)
        rows.append({"label": label, "minutes": minutes, **(r or {"failed": True})})
        print(f"{label}: " + ("failed" if r is None else f"{r['steps']} steps, final held-out "
                              f"{r['curve'][-1]['psnr']:.2f} dB"), flush=True)
    info = {"scene": a.scene, "render_size": render_size, "device": torch.cuda.get_device_name() if cuda else "cpu",
            "torch": torch.__version__, "python": platform.python_version(), "smoke": a.smoke,
            "total_s": round(time.perf_counter() - t0, 1)}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "gpu.json").write_text(json.dumps({**info, "runs": rows}, indent=1))
    print(f"\nsynthetic {a.scene} (sharp, known poses); {info['device']}, torch {info['torch']}, Python "
          f"{info['python']}; {info['total_s']} s in all\n" + table(rows, render_size))
    return 0 if all("failed" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
