"""Field-only against textured renders (image-based rendering on the learned geometry, issue 34):

    .venv/bin/python bench/textured.py eval RUN [RUN ...] [--sheet] [--blur]   # synthetic runs of bench/subject.py
    .venv/bin/python bench/textured.py time RUN [--repeats 3]                 # a 512x288 frame, both ways
    .venv/bin/python bench/textured.py frozen RUN --out sheet.png [--time 0.5]  # any run, a real clip's too

`eval` writes each run's source frames when it lacks them (`sources.ensure_sources`, from the scene it trained on),
then prints, for the synthetic capture's held-out views (same times as training frames, other angles) and its
frozen-time orbit, PSNR of the whole frame, of the rest of the frame (everything but the movers: the generator's
exact masks) and of the movers' pixels, for the fields' render, the textured render, and the textured render with
the geometry right (`true geometry`: every pixel's surface at the generator's true depth, the movers' pixels in the
dynamic layer, and the sources' visibility tested against their true depth: what the path gives when the fields'
geometry is exact). `--sheet` writes RUN/textured_sheet.png: four orbit views and two held-out views, columns
truth | field-only | textured | true geometry, the movers outlined in magenta.
`time` renders the run's first training camera at 512x288 with each path, alternating (`--repeats` times, the
first a warm-up), and prints the seconds, their medians and the ratio; run it alone on the machine. `frozen` is for a real clip (no ground truth): the moment
`--time` frozen, seen from four captured cameras around it, rows of the captured frame nearest that time |
field-only | textured.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import masked_psnr, synthetic_scenes, view_set  # noqa: E402


def _load(run: Path):
    from nsff_core.novel_views import load_trained_model
    from nsff_core.sources import ensure_sources

    model = load_trained_model(run)
    return model, ensure_sources(run, model)


def true_geometry_sources(run: Path, model, capture: Path, scene: Path):
    """The run's sources with every frame's depth map replaced by the generator's true depth (normalised units),
    in a copy beside the run (RUN/sources_truth)."""
    from nsff_core.files import read_json
    from nsff_core.sources import SOURCES, SourceFrames

    folder = run / "sources_truth"
    if not (folder / SOURCES / "sources.json").exists():
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(run / SOURCES, folder / SOURCES)
        tf = read_json(scene / "transforms.json")
        scale = model.meta.normalization["scale"]
        for f, name in zip(tf["frames"], model.meta.names):
            depth = np.load(capture / "train" / "gt" / f"{f.get('frame_index', 0):05d}.npz")["depth"]
            maps = dict(np.load(folder / SOURCES / "maps" / f"{name}.npz"))
            maps["depth"] = (depth * scale).astype(np.float16)
            np.savez(folder / SOURCES / "maps" / f"{name}.npz", **maps)
    shutil.copy(run / "config.json", folder / "config.json")
    return SourceFrames(folder, model)


def render_true_geometry(model, truth_sources, v: dict) -> np.ndarray:
    """A view textured with the geometry right: each pixel one surface at the true depth, in the dynamic layer on
    the movers' pixels and in the static one elsewhere; the fields' full render where no source sees it."""
    import torch

    from nsff_core.novel_views import frame_interval
    from nsff_core.rays import pixel_centres
    from nsff_core.scene_data import SceneMeta
    from nsff_core.sources import ViewTexture
    from subject import _true_ndc_depth

    intr = v["intrinsics"]
    c2w = torch.tensor(model.meta.normalize(v["c2w"]), dtype=torch.float32)
    n, r = frame_interval(model.meta.times, v["time"])
    assert r == 0.0, "the synthetic views are at frame times"
    uv = pixel_centres(intr.width, intr.height, c2w.device)
    rays = model.ndc_rays(c2w, uv, intr.fx, intr.fy, intr.cx, intr.cy)
    with torch.no_grad():
        rgb = model.render_mode(rays, SceneMeta.field_time(model.meta.times[n]), "full")["rgb"]
        s = _true_ndc_depth(model, c2w, intr, uv, torch.from_numpy(np.load(v["gt"])["depth"].reshape(-1)).float())
        m = torch.from_numpy(v["dynamic"].reshape(-1)).float()
        out = {"rgb": rgb, "static_rgb": rgb * (1 - m)[:, None], "static_opacity": 1 - m, "static_s": s,
               "dynamic_rgb": rgb * m[:, None], "dynamic_opacity": m, "dynamic_s": s, "dynamic_spread": 0 * s}
        img = ViewTexture(truth_sources, c2w, intr.height, n).shade(rays, out)
    return img.reshape(intr.height, intr.width, 3).clamp(0, 1).numpy()


def figures(run: Path, capture: Path, scene: Path) -> tuple[dict, dict]:
    """{set: {render: {whole, rest, movers}}} means over the views, and the rendered images {set: [(view, {render:
    image})]} for the sheet."""
    from nsff_core.novel_views import render_view

    model, sources = _load(run)
    truth = true_geometry_sources(run, model, capture, scene)
    out, images = {}, {}
    for name in ("held_out", "orbit"):
        rows = {"field": [], "textured": [], "true geometry": []}
        images[name] = []
        for v in view_set(capture, name):
            v["gt"] = capture / name / "gt" / f"{v['name']}.npz"
            imgs = {"field": render_view(model, v["c2w"], v["intrinsics"], v["time"]),
                    "textured": render_view(model, v["c2w"], v["intrinsics"], v["time"], sources=sources),
                    "true geometry": render_true_geometry(model, truth, v)}
            mov = v["dynamic"]
            for k, img in imgs.items():
                rows[k].append([masked_psnr(img, v["image"], np.ones_like(mov)), masked_psnr(img, v["image"], ~mov),
                                masked_psnr(img, v["image"], mov)])
            images[name].append((v, imgs))
        out[name] = {k: dict(zip(("whole", "rest", "movers"), np.nanmean(np.array(r), 0).round(2).tolist()))
                     for k, r in rows.items()}
    return {"run": run.name, "step": model.step, **out}, images


def sheet(images: dict, path: Path) -> Path:
    from nsff_core.images import write_rgb
    from subject import outlined_row

    orbit, held = images["orbit"], images["held_out"]
    picks = [orbit[k] for k in np.linspace(0, len(orbit) - 1, 4).round().astype(int)] + \
        [held[k] for k in (0, len(held) // 2)]
    rows = [outlined_row([v["image"]] + [imgs[k] for k in ("field", "textured", "true geometry")], v["dynamic"])
            for v, imgs in picks]
    write_rgb(path, np.concatenate(rows, 0))
    return path


def timing(run: Path, repeats: int, size=(512, 288)) -> dict:
    """Seconds of each path for the run's first training camera at `size`, the two alternating so that a change
    in the machine's speed falls on both; the first of each is a warm-up (not in the medians)."""
    import torch

    from nsff_core.novel_views import render_view

    model, sources = _load(run)
    meta = model.meta
    intr = meta.intrinsics.scaled(*size)
    out = {"field": [], "textured": []}
    with torch.no_grad():
        for _ in range(repeats):
            for name, src in (("field", None), ("textured", sources)):
                t = time.perf_counter()
                render_view(model, meta.world_cameras()[0], intr, float(meta.times[0]), sources=src)
                out[name].append(round(time.perf_counter() - t, 3))
    med = {k: float(np.median(v[1:] if len(v) > 1 else v)) for k, v in out.items()}
    return {**out, "median_s": med, "ratio": round(med["textured"] / med["field"], 2)}


def frozen(run: Path, path: Path, at: float) -> Path:
    """`bench/subject.py sheet`'s rows (the captured frame nearest the time | ...): field-only | textured."""
    from nsff_core.novel_views import render_view
    from nsff_core.sources import ensure_sources
    from subject import frozen_sheet

    def cells(model, c2w, intr, t):
        sources = ensure_sources(run, model)
        return [render_view(model, c2w, intr, t, sources=s) for s in (None, sources)]
    return frozen_sheet(run, path, at, cells=cells)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("eval")
    e.add_argument("runs", nargs="+", type=Path)
    e.add_argument("--sheet", action="store_true")
    e.add_argument("--blur", action="store_true", help="the runs trained on the motion-blurred scene")
    tm = sub.add_parser("time")
    tm.add_argument("run", type=Path)
    tm.add_argument("--repeats", type=int, default=3)
    fr = sub.add_parser("frozen")
    fr.add_argument("run", type=Path)
    fr.add_argument("--out", type=Path, required=True)
    fr.add_argument("--time", type=float, default=0.5)
    a = p.parse_args()
    if a.cmd == "eval":
        scenes = synthetic_scenes()
        print("| run | step | set | render | whole | rest of frame | movers |\n|---|---|---|---|---|---|---|")
        for run in a.runs:
            fig, images = figures(run, scenes["capture"], scenes["blur" if a.blur else "sharp"])
            (run / "textured.json").write_text(json.dumps(fig, indent=1))
            for name in ("held_out", "orbit"):
                for k, m in fig[name].items():
                    print(f"| {run.name} | {fig['step']} | {name} | {k} | {m['whole']:.2f} | {m['rest']:.2f} | "
                          f"{m['movers']:.2f} |", flush=True)
            if a.sheet:
                print(sheet(images, run / "textured_sheet.png"))
    elif a.cmd == "time":
        print(json.dumps(timing(a.run, a.repeats)))
    else:
        print(frozen(a.run, a.out, a.time))
    return 0


if __name__ == "__main__":
    sys.exit(main())
