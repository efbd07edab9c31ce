"""Ablation of the NSFF-RFCT additions on the synthetic scene, in the form of the paper's Table I.

    .venv/bin/python bench/ablation.py [--steps 1500] [--sets sharp,blur] [--variants ...] [--jobs 2]
                                       [--family cpu|fast]

For each set (sharp frames, and the motion-blurred variant with the sharp frames' poses) it prepares the
scene from its known poses, trains every variant with the same number of steps, and prints PSNR / SSIM /
LPIPS on the held-out views (same times, other angles) and on the frozen-time orbit, plus the PSNR of the
static-only render (dynamic objects removed) against the set rendered without its movers. Results go to
bench/out/ablation/results.json; runs are kept under bench/out/ablation/runs/.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import OUT as BENCH_OUT  # noqa: E402
from scenes import SYNTHETIC_RUN, evaluate_sets, print_table, synthetic_scenes  # noqa: E402

OUT = BENCH_OUT / "ablation"

# variant name -> (preset, overrides); every addition on top of plain NSFF, then all of them together. The
# presets are of a family: cpu (nsff-cpu, rfct-cpu: MLP fields) or fast (nsff-fast, rfct-fast: grid fields).
VARIANTS = {
    "NSFF": ("nsff", []),
    "+DSK": ("nsff", ["model.kernel.enabled=true", "loss.cycle=0"]),
    "+L_dy": ("nsff", ["loss.dy=0.01"]),
    "+L_Ds": ("nsff", ["loss.ds=0.001"]),
    "NSFF-RFCT": ("rfct", []),
}


def _worker(args) -> int:
    """Train one variant and evaluate it (run in a subprocess so jobs share the cores fairly)."""
    import torch

    from nsff_core.config import apply_overrides, preset
    from nsff_core.novel_views import load_trained_model
    from nsff_core.trainer import Trainer

    torch.set_num_threads(args.threads)
    name = args.variant
    pre, overrides = VARIANTS[name]
    pre = f"{pre}-{args.family}"
    cfg = apply_overrides(preset(pre), SYNTHETIC_RUN + overrides + args.set)
    cfg.train.preview_every = 10 ** 9
    run = Path(args.run)
    t0 = time.perf_counter()
    if (run / "config.json").exists():
        trainer = Trainer(None, run, resume=True)
    else:
        trainer = Trainer(args.scene, run, cfg)
    trainer.train(steps=args.steps)
    train_s = time.perf_counter() - t0
    model = load_trained_model(run)
    cap = Path(args.capture)
    res = {"variant": name, "set": args.set_name, "steps": args.steps, "train_s": round(train_s, 1),
           "preset": pre, "overrides": overrides + args.set}
    res.update(evaluate_sets(model, cap, orbit_every=3))  # every 3rd orbit view keeps CPU evaluation short
    (run / "ablation.json").write_text(json.dumps(res, indent=1))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1500, help="training steps per variant (the shared budget)")
    p.add_argument("--sets", default="sharp,blur")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--height", type=int, default=144)
    p.add_argument("--frames", type=int, default=36)
    p.add_argument("--jobs", type=int, default=2, help="variants trained at once (one thread each)")
    p.add_argument("--set", action="append", default=[], help="extra override for every variant")
    p.add_argument("--family", default="cpu", choices=["cpu", "fast"], help="the presets: *-cpu or *-fast")
    p.add_argument("--tag", default="", help="suffix for the runs folder (e.g. a sweep value)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--variant", help=argparse.SUPPRESS)
    p.add_argument("--run", help=argparse.SUPPRESS)
    p.add_argument("--scene", help=argparse.SUPPRESS)
    p.add_argument("--capture", help=argparse.SUPPRESS)
    p.add_argument("--set-name", help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        return _worker(a)

    scenes = synthetic_scenes(a.width, a.height, a.frames)
    jobs = []
    for set_name in a.sets.split(","):
        for v in a.variants.split(","):
            family = "" if a.family == "cpu" else f"_{a.family}"  # cpu runs keep their earlier folder names
            run = OUT / "runs" / f"{set_name}_{v}{family}{a.tag}_{a.steps}"
            jobs.append((set_name, v, run))

    def launch(job):
        set_name, v, run = job
        if (run / "ablation.json").exists():
            return json.loads((run / "ablation.json").read_text())
        cmd = [sys.executable, __file__, "--worker", "--variant", v, "--run", str(run), "--scene",
               str(scenes[set_name]), "--capture", str(scenes["capture"]), "--set-name", set_name,
               "--steps", str(a.steps), "--threads", "1", "--family", a.family] + [f"--set={s}" for s in a.set]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if r.returncode != 0:
            print(f"{set_name} {v} failed:\n{r.stderr[-2000:]}", file=sys.stderr)
            return None
        res = json.loads((run / "ablation.json").read_text())
        print(f"done {set_name:5s} {v:10s} held-out PSNR {res['held_out']['psnr']:.2f} ({res['train_s']:.0f} s)",
              flush=True)
        return res

    with ThreadPoolExecutor(a.jobs) as ex:
        results = [r for r in ex.map(launch, jobs) if r]
    OUT.mkdir(parents=True, exist_ok=True)
    family = "" if a.family == "cpu" else f"_{a.family}"
    (OUT / f"results{family}{a.tag}_{a.steps}.json").write_text(json.dumps(results, indent=1))

    print(f"\nSynthetic scene {a.width}x{a.height}, {a.frames} frames; {a.family} presets; {a.steps} steps per "
          "variant; metrics PSNR (dB) / SSIM / LPIPS (AlexNet)")
    print_table(["set", "method"], "train s", [([r["set"], r["variant"]], r, f"{r['train_s']:.0f}") for r in results])
    return 0


if __name__ == "__main__":
    sys.exit(main())
