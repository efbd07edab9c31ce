"""The benchmark scenes: one synthetic capture (cached under bench/out/) prepared from its known poses,
sharp and motion-blurred. Shared by the bench scripts."""
from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(os.environ.get("BULLETTIME_BENCH_OUT", ROOT / "bench" / "out"))  # where scenes and runs are kept
# config overrides of every bench run on the synthetic capture: it has its own held-out views, so every frame
# trains (no 9:1 split), as in the figures of the stops before the split existed
SYNTHETIC_RUN = ["train.holdout_every=0"]


def synthetic_scenes(width: int = 256, height: int = 144, frames: int = 36, footage: bool = True,
                     set_name: str = "room") -> dict[str, Path]:
    """{"capture": the synthetic capture, "sharp": its scene, "blur": the motion-blurred scene}. Without
    `footage`, the sharp frames alone, no blurred variant and no mp4 (a quarter of the rendering, and no
    ffmpeg needed: the GPU machine has none), unless the whole capture is cached already. `set_name`: "room"
    (the synthetic default) or "studio" (synthetic.STUDIO: a subject at the point a 100-degree arc circles)."""
    from dataclasses import replace

    from nsff_core.prepare.options import FrameSelection
    from nsff_core.prepare.pipeline import PrepareOptions, prepare
    from nsff_core.synthetic import STUDIO, SyntheticConfig, generate

    cap = OUT / f"synthetic_{width}x{height}_{frames}{'' if set_name == 'room' else '_' + set_name}"
    if not footage and not (cap / "meta.json").exists():
        cap = cap.with_name(cap.name + "_frames_only")
    if not (cap / "meta.json").exists():
        base = STUDIO if set_name == "studio" else SyntheticConfig(set=set_name)
        generate(cap, replace(base, width=width, height=height, frames=frames, blur_subframes=7 if footage else 0,
                              clip=footage))
    scenes = {"capture": cap}
    for name, src in (("sharp", "train"), ("blur", "train_blur"))[:2 if (cap / "train_blur").exists() else 1]:
        scene = OUT / f"{cap.name}_scene_{name}"
        if not (scene / "transforms.json").exists():
            # every frame, at full size: the figures of every stop are on the same frames
            prepare(cap / src, scene, PrepareOptions(selection=FrameSelection(height=None, target_frames=None),
                                                     force=True))
        scenes[name] = scene
    return scenes


def masked_psnr(img, ref, mask) -> float:
    """PSNR over the pixels of mask [H, W] (images [H, W, 3] in [0, 1]); nan for an empty mask."""
    import numpy as np

    if not mask.any():
        return float("nan")
    return float(-10 * np.log10(max(float(((img - ref) ** 2)[mask].mean()), 1e-10)))


def view_set(capture: Path, name: str) -> list[dict]:
    """The views of capture/name (held_out, orbit) with their movers' masks ("dynamic" [H, W] bool)."""
    import numpy as np

    from nsff_core.evaluation import read_views

    views = read_views(capture / name / "transforms.json")
    for v in views:
        v["dynamic"] = np.load(capture / name / "gt" / f"{v['name']}.npz")["dynamic"]
    return views


def held_out_psnr(model, capture: Path, every: int = 1) -> tuple[float, float]:
    """Mean PSNR of every `every`-th held-out view: the whole frame and the movers' pixels."""
    import numpy as np

    from nsff_core.novel_views import render_view

    rows = []
    for v in view_set(capture, "held_out")[::every]:
        img = render_view(model, v["c2w"], v["intrinsics"], v["time"])
        rows.append((masked_psnr(img, v["image"], np.ones_like(v["dynamic"])), masked_psnr(img, v["image"], v["dynamic"])))
    whole, moving = np.nanmean(np.array(rows), 0)
    return float(whole), float(moving)


def render_times(model, repeats: int, size: tuple[int, int] = (512, 288)) -> list[float]:
    """Seconds to render the first training camera at `size` (512x288), `repeats` times (the first includes
    warm-up)."""
    import time

    import torch

    from nsff_core.novel_views import render_view

    meta = model.meta
    intr = meta.intrinsics.scaled(*size)
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            t = time.perf_counter()
            render_view(model, meta.world_cameras()[0], intr, float(meta.times[0]))
            times.append(time.perf_counter() - t)
    return times


def evaluate_sets(model, capture: Path, orbit_every: int = 1) -> dict:
    """Mean metrics on the capture's held-out views, its frozen-time orbit and (static-only) its static set."""
    from nsff_core.evaluation import evaluate

    sets = (("held_out", "full", 1), ("orbit", "full", orbit_every), ("static", "static", 1))
    return {name: evaluate(model, capture / name / "transforms.json", mode, every=every)["mean"]
            for name, mode, every in sets}


def print_table(head: list[str], tail: str, rows: list[tuple[list, dict, str]]) -> None:
    """A markdown table: the `head` columns, the metrics of `evaluate_sets`, then `tail`."""
    f = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    print("| " + " | ".join(head) + " | held-out PSNR | SSIM | LPIPS | orbit PSNR | SSIM | LPIPS | static-only PSNR"
          f" | {tail} |")
    print("|---" * (len(head) + 8) + "|")
    for lead, m, last in rows:
        h, o, s = m["held_out"], m["orbit"], m["static"]
        cells = [*map(str, lead), f(h["psnr"]), f(h["ssim"]), f(h["lpips"]), f(o["psnr"]), f(o["ssim"]),
                 f(o["lpips"]), f(s["psnr"]), last]
        print("| " + " | ".join(cells) + " |")
