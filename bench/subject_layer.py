"""Is the subject in every frame of the shot? The subject layer (issue 46) against the textured and field-only
renders of the same run:

    .venv/bin/python bench/subject_layer.py train --scene-set room|studio [--minutes 6 | --steps N] [--seed 0] [--preset P]
    .venv/bin/python bench/subject_layer.py eval RUN [RUN ...] --scene-set room|studio [--sheet]
    .venv/bin/python bench/subject_layer.py frozen RUN --out sheet.png [--time 0.5]   # any run, a real clip's too

`train` trains a preset (the service's default) on the sharp synthetic scene of bench/scenes.py, the room set
(movers in front of and behind the point its 40-degree arc looks at) or the studio set (a subject at the point a
100-degree arc circles, standing on the floor and jumping once), for `--minutes` of wall time, then evaluates it.
`eval` bakes each run's subject layer when it lacks one (`sources.ensure_sources`) and prints for the held-out
views (same times as training frames, other angles) and the frozen-time orbit, per render (field-only, textured,
textured with the subject layer): PSNR of the whole frame, of the rest and of the movers' pixels (the generator's
exact masks); the movers' PSNR after a Gaussian blur of 4 px (both images: is the subject there, whatever its
texel alignment); LPIPS over the movers' box; and for the subject layer its alpha's IoU with the true movers'
mask (median and worst view). Then the placement: over the training frames, the median relative error of the
subject layer's depth at the pixels it shares with the true movers, against the fields' own depth there.
`--sheet` writes RUN/subject_layer_sheet.png: four orbit views and two held-out views, columns truth |
field-only | textured | subject layer, the movers outlined in magenta. `frozen` is for a real clip (no ground
truth): the moment `--time` frozen, seen from four captured cameras around it, rows of the captured frame
nearest that time | textured | subject layer.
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

from scenes import OUT as BENCH_OUT  # noqa: E402
from scenes import SYNTHETIC_RUN, masked_psnr, synthetic_scenes, view_set  # noqa: E402

from nsff_core.synthetic.config import SETS  # noqa: E402

OUT = BENCH_OUT / "subject_layer"
BLUR_PX = 4.0
RENDERS = ("field", "textured", "subject")


def _blurred_psnr(img, ref, mask) -> float:
    import cv2

    b = lambda x: cv2.GaussianBlur(np.asarray(x, np.float32), (0, 0), BLUR_PX)  # noqa: E731
    return masked_psnr(b(img), b(ref), mask)


def _box_lpips(lpips, img, ref, mask, pad: int = 8, least: int = 32) -> float:
    """LPIPS over the movers' bounding box grown by `pad` (and to at least `least` pixels a side)."""
    if lpips is None or not mask.any():
        return float("nan")
    ys, xs = np.nonzero(mask)
    H, W = mask.shape
    cy, cx = (ys.min() + ys.max()) // 2, (xs.min() + xs.max()) // 2
    hy = max((ys.max() - ys.min()) // 2 + pad, least // 2)
    hx = max((xs.max() - xs.min()) // 2 + pad, least // 2)
    y0, y1, x0, x1 = max(0, cy - hy), min(H, cy + hy), max(0, cx - hx), min(W, cx + hx)
    return float(lpips(np.ascontiguousarray(img[y0:y1, x0:x1], np.float32),
                       np.ascontiguousarray(ref[y0:y1, x0:x1], np.float32)))


def _sources(run: Path, model):
    from nsff_core.config import SubjectConfig
    from nsff_core.sources import SourceFrames, ensure_sources

    with_layer = ensure_sources(run, model)
    return {"field": None, "textured": SourceFrames(run, model, subject=SubjectConfig(layer=False)),
            "subject": with_layer}


def placement_error(run: Path, model, capture: Path, scene: Path) -> dict:
    """Median over the training frames of the median |depth / true depth - 1| at the pixels where the subject
    layer and the true movers' mask agree: the layer's depth, and the fields' own (the sources' maps)."""
    from nsff_core.files import read_json
    from nsff_core.sources import SOURCES
    from nsff_core.subject.layer import SUBJECT

    tf = read_json(scene / "transforms.json")
    scale = model.meta.normalization["scale"]
    layer, field = [], []
    for f, name in zip(tf["frames"], model.meta.names):
        gt = np.load(capture / "train" / "gt" / f"{f.get('frame_index', 0):05d}.npz")
        baked = np.load(run / SOURCES / SUBJECT / f"{name}.npz")
        both = (baked["alpha"].astype(np.float32) > 0.5) & gt["dynamic"]
        if both.sum() < 10:
            continue
        true = gt["depth"][both]
        layer.append(float(np.median(np.abs(baked["depth"].astype(np.float32)[both] / scale / true - 1))))
        maps = np.load(run / SOURCES / "maps" / f"{name}.npz")["depth"].astype(np.float32)
        field.append(float(np.median(np.abs(maps[both] / scale / true - 1))))
    return {"frames": len(layer), "layer": float(np.median(layer)) if layer else float("nan"),
            "field": float(np.median(field)) if field else float("nan")}


def figures(run: Path, capture: Path, scene: Path) -> tuple[dict, dict]:
    import torch

    from nsff_core.metrics import load_lpips
    from nsff_core.novel_views import load_trained_model, render_view

    model = load_trained_model(run)
    sources = _sources(run, model)
    layer = sources["subject"].subject_layer
    lpips = load_lpips()
    out, images = {"run": run.name, "step": model.step}, {}
    for name in ("held_out", "orbit"):
        rows, ious = {k: [] for k in RENDERS}, []
        images[name] = []
        for v in view_set(capture, name):
            mov, ref = v["dynamic"], v["image"]
            imgs = {k: render_view(model, v["c2w"], v["intrinsics"], v["time"], sources=sources[k]) for k in RENDERS}
            for k, img in imgs.items():
                rows[k].append([masked_psnr(img, ref, np.ones_like(mov)), masked_psnr(img, ref, ~mov),
                                masked_psnr(img, ref, mov), _blurred_psnr(img, ref, mov),
                                _box_lpips(lpips, img, ref, mov)])
            if layer is not None:
                c2w = torch.tensor(model.meta.normalize(v["c2w"]), dtype=torch.float32)
                alpha = layer.draw(c2w, v["intrinsics"], v["time"])[1].numpy() > 0.5
                ious.append(float((alpha & mov).sum() / max((alpha | mov).sum(), 1)))
            images[name].append((v, imgs))
        keys = ("whole", "rest", "movers", "movers_blurred", "movers_lpips")
        out[name] = {k: dict(zip(keys, np.nanmean(np.array(r), 0).round(3).tolist())) for k, r in rows.items()}
        out[name]["subject_iou"] = {"median": float(np.median(ious)) if ious else 0.0,
                                    "worst": float(np.min(ious)) if ious else 0.0}
    out["placement"] = placement_error(run, model, capture, scene)
    return out, images


def sheet(images: dict, path: Path) -> Path:
    from nsff_core.images import write_rgb
    from subject import outlined_row

    orbit, held = images["orbit"], images["held_out"]
    picks = [orbit[k] for k in np.linspace(0, len(orbit) - 1, 4).round().astype(int)] + \
        [held[k] for k in (0, len(held) // 2)]
    rows = [outlined_row([v["image"]] + [imgs[k] for k in RENDERS], v["dynamic"]) for v, imgs in picks]
    write_rgb(path, np.concatenate(rows, 0))
    return path


def train(a) -> Path:
    from nsff_core.config import DEFAULT_PRESET, apply_overrides, preset
    from nsff_core.trainer import Trainer

    scenes = synthetic_scenes(footage=False, set_name=a.scene_set)
    name = a.preset or DEFAULT_PRESET
    cfg = apply_overrides(preset(name), [*SYNTHETIC_RUN, "train.preview_every=1000000000", f"train.seed={a.seed}"])
    run = OUT / f"{a.scene_set}_{name}_seed{a.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
    t0 = time.perf_counter()
    result = Trainer(scenes["sharp"], run, cfg).train(steps=a.steps or None, minutes=None if a.steps else a.minutes)
    print(f"{run}: {result.step} steps in {time.perf_counter() - t0:.0f} s", flush=True)
    return run


def report(runs: list[Path], set_name: str, with_sheet: bool) -> None:
    scenes = synthetic_scenes(footage=False, set_name=set_name)
    print("| run | step | views | render | whole | rest | movers | movers, 4 px blur | movers' LPIPS |\n"
          "|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        fig, images = figures(run, scenes["capture"], scenes["sharp"])
        (run / "subject_layer.json").write_text(json.dumps(fig, indent=1))
        for name in ("held_out", "orbit"):
            for k in RENDERS:
                m = fig[name][k]
                print(f"| {run.name} | {fig['step']} | {name} | {k} | {m['whole']:.2f} | {m['rest']:.2f} | "
                      f"{m['movers']:.2f} | {m['movers_blurred']:.2f} | {m['movers_lpips']:.3f} |", flush=True)
        for name in ("held_out", "orbit"):
            iou = fig[name]["subject_iou"]
            print(f"{run.name} {name}: the layer's alpha IoU with the true movers median {iou['median']:.2f}, "
                  f"worst {iou['worst']:.2f}")
        p = fig["placement"]
        print(f"{run.name} placement over {p['frames']} frames: median depth error {100 * p['layer']:.1f}% "
              f"(the fields' own {100 * p['field']:.1f}%)")
        if with_sheet:
            print(sheet(images, run / "subject_layer_sheet.png"))


def frozen(run: Path, path: Path, at: float) -> Path:
    from nsff_core.novel_views import render_view
    from subject import frozen_sheet

    def cells(model, c2w, intr, t):
        sources = _sources(run, model)
        return [render_view(model, c2w, intr, t, sources=sources[k]) for k in ("textured", "subject")]
    return frozen_sheet(run, path, at, cells=cells)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--scene-set", choices=SETS, required=True)
    t.add_argument("--minutes", type=float, default=6.0)
    t.add_argument("--steps", type=int, default=0, help="train this many steps instead of --minutes")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--preset", default="")
    t.add_argument("--sheet", action="store_true")
    e = sub.add_parser("eval")
    e.add_argument("runs", nargs="+", type=Path)
    e.add_argument("--scene-set", choices=SETS, required=True)
    e.add_argument("--sheet", action="store_true")
    fr = sub.add_parser("frozen")
    fr.add_argument("run", type=Path)
    fr.add_argument("--out", type=Path, required=True)
    fr.add_argument("--time", type=float, default=0.5)
    a = p.parse_args()
    if a.cmd == "train":
        report([train(a)], a.scene_set, a.sheet)
    elif a.cmd == "eval":
        report(a.runs, a.scene_set, a.sheet)
    else:
        print(frozen(a.run, a.out, a.time))
    return 0


if __name__ == "__main__":
    sys.exit(main())
