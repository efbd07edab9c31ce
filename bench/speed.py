"""Fast-mode figures (issue 5), every preset in one run on the same machine and scene:

    .venv/bin/python bench/speed.py [--presets rfct-cpu,rfct-fast] [--minutes 6] [--marks 6] [--device auto]
    .venv/bin/python bench/speed.py --minutes 60,6     # issue 5's target: rfct-cpu for 60 min, rfct-fast for 6
    .venv/bin/python bench/speed.py --presets rfct-fast,rfct-cpu --minutes 6,60   # the same, rfct-fast first
    .venv/bin/python bench/speed.py --presets rfct-fast --device cuda --scene 512x288x48   # must-show 3 on a GPU

For each preset, on the sharp synthetic scene (`--scene`, default 256x144, 36 frames; known poses): trains
for `--minutes` (one figure for every preset, or one per preset), checkpointing at `--marks` evenly spaced
wall times, then prints the held-out PSNR at each mark (the PSNR against wall-time curve), training
throughput (rays/s), peak memory (RSS of the process that trained it, or CUDA peak), and the time to render
one 512x288 frame. Each preset trains in its own child process, so its memory figure is its own. Runs are
kept under bench/out/speed/.
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import OUT, SYNTHETIC_RUN, held_out_psnr, render_times, synthetic_scenes  # noqa: E402


def train_one(name: str, minutes: float, marks: int, device: str, overrides: list[str],
              size: tuple[int, int, int], log_every: int = 1, render_size: tuple[int, int] = (512, 288)) -> dict:
    """Train one preset with checkpoints at the marks; returns its figures (run in a child process). On a GPU
    give `log_every` > 1: a logged step waits for the device (the marks fall on logged steps). The render
    time is of a `render_size` frame (the key keeps the name 512x288 whatever the size)."""
    import numpy as np
    import torch

    from nsff_core.config import apply_overrides, preset
    from nsff_core.novel_views import load_trained_model, pick_device
    from nsff_core.trainer import Trainer

    scenes = synthetic_scenes(*size, footage=False)
    run = OUT / "speed" / f"{name}_{minutes:g}min_{time.strftime('%Y%m%d-%H%M%S')}"  # never reused
    # checkpoints only at the marks (and the end): periodic ones would push the early marks out of the kept few
    cfg = apply_overrides(preset(name), [*SYNTHETIC_RUN, f"train.keep_checkpoints={marks + 2}",
                                         "train.checkpoint_every=1000000000", f"train.log_every={log_every}",
                                         *overrides])
    times = [minutes * 60 * (k + 1) / marks for k in range(marks - 1)]
    t0 = time.perf_counter()
    holder: dict = {}

    def progress(stage: str, fraction: float, message: str) -> None:  # called on every logged step
        if stage == "train" and times and time.perf_counter() - t0 >= times[0]:
            times.pop(0)
            holder["trainer"].checkpoint()

    holder["trainer"] = trainer = Trainer(scenes["sharp"], run, cfg, device=device, progress=progress)
    error = None
    try:
        result = trainer.train(minutes=minutes, finish=False)  # scored here, from the checkpoints
        steps = result.step
    except RuntimeError as e:  # a CUDA error: keep the figures up to it, and say at which step
        error, steps = {"step": trainer.step, "message": str(e)[:2000]}, trainer.step
    train_s = time.perf_counter() - t0
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    step_time = {r["step"]: r["time_s"] for r in log}
    dev = pick_device(device)
    curve = []
    for ckpt in sorted((run / "checkpoints").glob("step_*.pt")):
        model = load_trained_model(run, dev, ckpt)
        whole, moving = held_out_psnr(model, scenes["capture"])
        curve.append({"step": model.step, "wall_s": step_time.get(model.step), "psnr": round(whole, 3),
                      "psnr_moving": round(moving, 3)})
    render_s = render_times(model, 2, render_size)  # the last: the first includes warm-up
    render_4 = render_times(load_trained_model(run, dev, render_samples=4), 2, render_size)
    peak = (torch.cuda.max_memory_allocated() / 2**20 if dev.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    last_s = float(np.max([r["time_s"] for r in log])) if log else train_s
    return {"preset": name, "overrides": overrides, "steps": steps, "train_s": round(train_s, 1),
            "steps_per_s": round(steps / last_s, 2), "rays_per_s": round(steps * cfg.train.rays / last_s, 1),
            "first_logged_step_s": log[0]["time_s"] if log else None,  # with train.compile: mostly compiling
            "peak_mb": round(peak), "peak_kind": "cuda allocated" if dev.type == "cuda" else "process RSS",
            "render_512x288_s": round(render_s[-1], 3), "render_512x288_s_4_samples": round(render_4[-1], 3),
            "curve": curve, "error": error, "device": torch.cuda.get_device_name() if dev.type == "cuda" else "cpu",
            "run": str(run)}


def run_child(name: str, minutes: float, marks: int, device: str, scene: str, overrides: list[str],
              log_every: int = 1, render_size: str = "512x288") -> dict | None:
    """`train_one` in a child process of its own (so its memory figure is its own); None if it failed."""
    cmd = [sys.executable, __file__, "--one", name, "--minutes", str(minutes), "--marks", str(marks),
           "--device", device, "--scene", scene, "--log-every", str(log_every), "--render-size", render_size,
           *[x for s in overrides for x in ("--set", s)]]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
    if out.returncode != 0 or not line:
        print(f"{name} {' '.join(overrides)} failed:\n{out.stderr[-3000:]}", file=sys.stderr)
        return None
    return json.loads(line[0][7:])


def reach_time(curve: list[dict], psnr: float) -> float | None:
    """The first wall time at which a curve reaches `psnr` (linear between marks), or None."""
    prev = None
    for p in curve:
        if p["psnr"] >= psnr:
            if prev is None or p["wall_s"] is None or prev["wall_s"] is None:
                return p["wall_s"]
            f = (psnr - prev["psnr"]) / max(p["psnr"] - prev["psnr"], 1e-9)
            return prev["wall_s"] + f * (p["wall_s"] - prev["wall_s"])
        prev = p
    return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="rfct-cpu,rfct-fast")
    p.add_argument("--minutes", default="6", help="minutes of training: one for all presets, or one per preset")
    p.add_argument("--marks", type=int, default=6)
    p.add_argument("--device", default="auto")
    p.add_argument("--set", action="append", default=[], help="config override for every preset")
    p.add_argument("--scene", default="256x144x36", help="the synthetic scene: WIDTHxHEIGHTxFRAMES")
    p.add_argument("--log-every", type=int, default=1, help="log (and so wait for the device) every n-th step")
    p.add_argument("--render-size", default="512x288", help="the frame size of the render time, WIDTHxHEIGHT")
    p.add_argument("--one", help=argparse.SUPPRESS)  # child process: train this preset, print JSON
    a = p.parse_args()
    names = a.presets.split(",")
    try:
        minutes = [float(m) for m in a.minutes.split(",")]
    except ValueError:
        p.error(f"--minutes {a.minutes!r}: give a number, or one number per preset separated by commas")
    try:
        size = tuple(int(v) for v in a.scene.lower().split("x"))
    except ValueError:
        size = ()
    if len(size) != 3 or min(size) < 2:
        p.error(f"--scene {a.scene!r}: give WIDTHxHEIGHTxFRAMES, e.g. 512x288x48")
    if a.one:
        render_size = tuple(int(v) for v in a.render_size.lower().split("x"))
        print("RESULT " + json.dumps(train_one(a.one, minutes[0], a.marks, a.device, a.set, size, a.log_every,
                                               render_size)))
        return 0
    if len(minutes) == 1:
        minutes *= len(names)
    if len(minutes) != len(names):
        p.error(f"--minutes has {len(minutes)} figures for {len(names)} presets")

    import torch

    synthetic_scenes(*size)  # prepare once, before the children
    rows = []
    for name, mins in zip(names, minutes):
        r = run_child(name, mins, a.marks, a.device, a.scene, a.set, a.log_every)
        if r is None:
            return 1
        rows.append(r)

    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() and a.device != "cpu" else "none"
    print(f"synthetic {size[0]}x{size[1]}, {size[2]} frames (sharp, known poses); minutes of training: "
          + ", ".join(f"{n} {m:g}" for n, m in zip(names, minutes)) + "; "
          f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, GPU {gpu}")
    print("| preset | step | wall s | held-out PSNR |\n|---|---|---|---|")
    for r in rows:
        for c in r["curve"]:
            print(f"| {r['preset']} | {c['step']} | {c['wall_s']} | {c['psnr']:.2f} |")
    print("\n| preset | minutes | steps | rays/s | peak MB | render 512x288 s | final PSNR |")
    print("|---|---|---|---|---|---|---|")
    for r, mins in zip(rows, minutes):
        print(f"| {r['preset']} | {mins:g} | {r['steps']} | {r['rays_per_s']} | {r['peak_mb']} ({r['peak_kind']}) | "
              f"{r['render_512x288_s']} | {r['curve'][-1]['psnr']:.2f} |")
    if len(rows) >= 2:
        # the reference is the longest run (the first if tied), whichever order the presets trained in
        b = max(range(len(rows)), key=lambda k: (minutes[k], -k))
        base, fast = rows[b], rows[next(k for k in reversed(range(len(rows))) if k != b)]
        target = base["curve"][-1]["psnr"]
        t = reach_time(fast["curve"], target)
        print(f"\n{fast['preset']} reaches {base['preset']}'s final {target:.2f} dB "
              + (f"after {t:.0f} s" if t is not None else "not within its budget")
              + f"; render time ratio {base['preset']}/{fast['preset']}: "
              f"{base['render_512x288_s'] / max(fast['render_512x288_s'], 1e-9):.2f}")
    for r in rows:
        print(f"run: {r['run']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
