"""Shots at the speed of the picture (issue 49): the rasterised render of a run's baked geometry against the
ray-marched textured render it stands in for, and both against the truth.

    .venv/bin/python bench/baked.py quality RUN [RUN ...] --scene-set room|studio [--sheet]
    .venv/bin/python bench/baked.py speed RUN [--sizes 256x144,512x288] [--views 4]

`quality`: on the synthetic set's held-out views (same times as training frames, other angles) and frozen-time
orbit (bench/scenes.py), for the ray-marched textured render and the rasterised one, each with the run's subject
layer where it has one: PSNR of the whole frame and of the movers' pixels (the generator's exact masks), LPIPS of
the whole frame, against the truth; and the PSNR between the two renders. `--sheet` writes RUN/baked_sheet.png:
three orbit and two held-out views, columns truth | ray-marched | rasterised.
`speed`: seconds a frame for field-only, ray-marched textured and rasterised renders at each size, over `--views`
orbit cameras (their intrinsics scaled; the median), after one warm-up render of each; the ratio ray-marched /
rasterised.
Run it alone on the machine: two cores shared make every figure meaningless.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import masked_psnr, synthetic_scenes, view_set  # noqa: E402

from nsff_core.synthetic.config import SETS  # noqa: E402

RENDERERS = ("ray-marched", "rasterised")


def _setup(run: Path):
    from nsff_core.novel_views import load_trained_model
    from nsff_core.sources import ensure_sources

    model = load_trained_model(run)
    return model, ensure_sources(run, model)


def quality(run: Path, capture: Path) -> tuple[dict, dict]:
    from nsff_core.metrics import load_lpips
    from nsff_core.novel_views import render_view

    model, sources = _setup(run)
    lpips = load_lpips()
    out, images = {"run": run.name, "step": model.step}, {}
    for name in ("held_out", "orbit"):
        rows, between, images[name] = {k: [] for k in RENDERERS}, [], []
        for v in view_set(capture, name):
            ref, mov = v["image"], v["dynamic"]
            imgs = {k: render_view(model, v["c2w"], v["intrinsics"], v["time"], sources=sources, renderer=k)
                    for k in RENDERERS}
            for k, img in imgs.items():
                rows[k].append([masked_psnr(img, ref, np.ones_like(mov)), masked_psnr(img, ref, mov),
                                float(lpips(img.astype(np.float32), ref.astype(np.float32)))])
            between.append(masked_psnr(imgs["rasterised"], imgs["ray-marched"], np.ones_like(mov)))
            images[name].append((v, imgs))
        out[name] = {k: dict(zip(("whole", "movers", "lpips"), np.nanmean(np.array(r), 0).round(3).tolist()))
                     for k, r in rows.items()}
        out[name]["between"] = round(float(np.mean(between)), 2)
    return out, images


def sheet(images: dict, path: Path) -> Path:
    from nsff_core.images import write_rgb

    rows = [[v["image"], *(imgs[k] for k in RENDERERS)] for name, picks in (("orbit", (0, 12, 23)),
                                                                            ("held_out", (2, 9)))
            for i, (v, imgs) in enumerate(images[name]) if i in picks]
    write_rgb(path, np.concatenate([np.concatenate(r, 1) for r in rows], 0))
    return path


def speed(run: Path, capture: Path, sizes: list[tuple[int, int]], views: int) -> dict:
    import torch

    from nsff_core.novel_views import render_at

    model, sources = _setup(run)
    cams = view_set(capture, "orbit")
    cams = [cams[i] for i in np.linspace(0, len(cams) - 1, views).astype(int)]
    out = {}
    for w, h in sizes:
        row = {}
        for how in ("field", *RENDERERS):
            kw = {} if how == "field" else {"sources": sources, "renderer": how}
            times = []
            for k, v in enumerate([cams[0], *cams]):  # the first is a warm-up
                c2w = torch.tensor(model.meta.normalize(v["c2w"]), dtype=torch.float32)
                t0 = time.perf_counter()
                render_at(model, c2w, v["intrinsics"].scaled(w, h), v["time"], **kw)
                if k:
                    times.append(time.perf_counter() - t0)
            row[how] = round(float(np.median(times)), 4)
        row["ratio"] = round(row["ray-marched"] / row["rasterised"], 1)
        out[f"{w}x{h}"] = row
        print(f"{run.name} {w}x{h}: " + ", ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("quality")
    q.add_argument("runs", nargs="+", type=Path)
    q.add_argument("--scene-set", choices=SETS, required=True)
    q.add_argument("--sheet", action="store_true")
    s = sub.add_parser("speed")
    s.add_argument("run", type=Path)
    s.add_argument("--scene-set", choices=SETS, required=True)
    s.add_argument("--sizes", default="256x144,512x288")
    s.add_argument("--views", type=int, default=4)
    a = p.parse_args()
    capture = synthetic_scenes(footage=False, set_name=a.scene_set)["capture"]
    if a.cmd == "speed":
        sizes = [tuple(int(x) for x in s.split("x")) for s in a.sizes.split(",")]
        fig = speed(a.run, capture, sizes, a.views)
        (a.run / "baked_speed.json").write_text(json.dumps(fig, indent=1))
        return 0
    print("| run | views | render | whole | movers | LPIPS | between |\n|---|---|---|---|---|---|---|")
    for run in a.runs:
        fig, images = quality(run, capture)
        (run / "baked_quality.json").write_text(json.dumps(fig, indent=1))
        for name in ("held_out", "orbit"):
            for k in RENDERERS:
                m = fig[name][k]
                print(f"| {run.name} | {name} | {k} | {m['whole']:.2f} | {m['movers']:.2f} | {m['lpips']:.3f} | "
                      f"{fig[name]['between'] if k == 'rasterised' else ''} |", flush=True)
        if a.sheet:
            print(sheet(images, run / "baked_sheet.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
