"""`eval`: render each view of a transforms.json at its pose, intrinsics and time, and score it."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from nsff_core.cameras import Intrinsics
from nsff_core.config import RENDERERS
from nsff_core.files import read_json
from nsff_core.images import read_rgb, write_rgb
from nsff_core.metrics import image_metrics, load_lpips
from nsff_core.model import NSFFModel
from nsff_core.novel_views import render_at, render_frame, render_view
from nsff_core.progress import Progress, silent
from nsff_core.scene_data import SceneData, SceneMeta
from nsff_core.sources import SourceFrames


def read_views(transforms: str | Path) -> list[dict]:
    """Views of a nerfstudio transforms.json: {name, image [H, W, 3] float, c2w [4, 4], intrinsics, time}."""
    transforms = Path(transforms)
    tf = read_json(transforms)
    views = []
    for k, f in enumerate(tf.get("frames") or []):
        if "time" not in f:
            raise ValueError(f"{transforms}: frames[{k}] has no 'time'; every evaluation view needs one in [0, 1]")
        intr = Intrinsics.of_frame(tf, f)
        img = read_rgb(transforms.parent / f["file_path"]).astype(np.float32) / 255.0
        if img.shape[:2] != (intr.height, intr.width):
            intr = intr.scaled(img.shape[1], img.shape[0])
        views.append({"name": Path(f["file_path"]).stem, "image": img, "time": float(f["time"]),
                      "c2w": np.asarray(f["transform_matrix"], dtype=np.float64), "intrinsics": intr})
    if not views:
        raise ValueError(f"{transforms} has no frames to evaluate")
    return views


def _means(rows: list[dict], lpips) -> dict:
    return {key: (float(np.mean([r[key] for r in rows])) if lpips is not None or key != "lpips" else "unavailable")
            for key in ("psnr", "ssim", "lpips")}


def evaluate(model: NSFFModel, transforms: str | Path, mode: str = "full", render_dir: str | Path | None = None,
             progress: Progress = silent, every: int = 1, sources: SourceFrames | None = None) -> dict:
    """Per-view and mean PSNR / SSIM / LPIPS ("unavailable" without local AlexNet weights) over every
    `every`-th view: of the textured render where `sources` are given, with the fields' own render's figures
    beside them under "field_only" (the comparison in one command); of the fields' render without."""
    lpips = load_lpips(model.c2w.device)
    views = read_views(transforms)[::every]
    dev = model.c2w.device
    rows, field_rows = [], []
    for k, v in enumerate(views):
        gt = torch.from_numpy(v["image"]).to(dev)
        field = render_view(model, v["c2w"], v["intrinsics"], v["time"], mode)
        field_m = image_metrics(torch.from_numpy(field).to(dev), gt, lpips)
        img, m = field, field_m
        if sources is not None:
            img = render_view(model, v["c2w"], v["intrinsics"], v["time"], mode, sources=sources)
            m = image_metrics(torch.from_numpy(img).to(dev), gt, lpips)
            field_rows.append(field_m)
        if render_dir is not None:
            write_rgb(Path(render_dir) / f"{v['name']}.png", img)
        rows.append({"view": v["name"], "time": v["time"], **m,
                     **({"field_only": field_m} if sources is not None else {})})
        progress("eval", (k + 1) / len(views), f"view {k + 1}/{len(views)} psnr {m['psnr']:.2f}")
    out = {"views": rows, "mean": _means(rows, lpips), "mode": mode, "textured": sources is not None,
           "step": getattr(model, "step", None), "lpips_net": "alexnet-v0.1" if lpips is not None else "unavailable",
           "transforms": str(transforms)}
    if sources is not None:
        out["field_only"] = {"mean": _means(field_rows, lpips)}
    return out


def score_held_out(model: NSFFModel, data: SceneData, frames: list[int], progress: Progress = silent,
                   sources: SourceFrames | None = None, renderer: str = RENDERERS[0]) -> dict:
    """A scene's quality on its own held-out frames (`SceneData.hold_out`): each rendered at its camera and time
    and scored against the frame. Returns the means of PSNR, SSIM, LPIPS ("unavailable" without local AlexNet
    weights) and of the PSNR inside the frames' motion masks (`psnr_moving`: the subject's pixels; None where
    no frame has moving pixels), with the frames' indices and names: of the textured render where `sources` are
    given (they must leave `frames` out: a frame is never its own source), drawn by `renderer` (the shots' own by
    default) and named under "renderer", with the fields' own figures under "field_only"; of the fields' render
    without."""
    lpips = load_lpips(model.c2w.device)
    if sources is not None and set(frames) & set(sources.usable):
        raise ValueError("the held-out frames must not be sources of their own score: load the sources with "
                         "exclude=the held-out frames")
    shown: dict[str, list] = {"textured": [], "field": []}
    for n, k in enumerate(frames):
        c2w, intr, t = model.c2w[k], model.meta.frame_intrinsics[k], SceneMeta.field_time(model.meta.times[k])
        gt, mask = data.images[k].to(c2w.device), data.masks[k].to(c2w.device)
        renders = {"field": render_frame(model, c2w, intr, t)["rgb"]}
        if sources is not None:  # what a shot at that camera and time shows (`novel_views.render_at`)
            renders["textured"] = render_at(model, c2w, intr, float(model.meta.times[k]), sources=sources,
                                            renderer=renderer)
        for name, img in renders.items():
            img = img.clamp(0, 1)
            moving = float(-10 * torch.log10(((img - gt) ** 2)[mask].mean().clamp_min(1e-10))) if mask.any() else None
            shown[name].append({**image_metrics(img, gt, lpips), "psnr_moving": moving})
        progress("eval", (n + 1) / len(frames), f"held-out frame {n + 1}/{len(frames)}")

    def summary(rows: list[dict]) -> dict:
        mean = {key: round(v, 4) if isinstance(v, float) else v for key, v in _means(rows, lpips).items()}
        moving = [r["psnr_moving"] for r in rows if r["psnr_moving"] is not None]
        return {**mean, "psnr_moving": round(float(np.mean(moving)), 4) if moving else None}

    names = {"frames": list(frames), "names": [model.meta.names[k] for k in frames]}
    if sources is None:
        return {**summary(shown["field"]), **names}
    return {**summary(shown["textured"]), "textured": True, "renderer": renderer, "field_only": summary(shown["field"]),
            **names}


@torch.no_grad()
def render_rate(model: NSFFModel, sources: SourceFrames, frame: int = 0, renderer: str = RENDERERS[0]) -> float:
    """Seconds a textured megapixel takes on this host: frame `frame` rendered at its camera and time as a shot
    renders it (`novel_views.render_at`, the shots' renderer), after one small warm-up render; what a studio's
    estimate of a shot's render time scales from (frames x width x height)."""
    c2w, intr = model.c2w[frame], model.meta.frame_intrinsics[frame]
    t = float(model.meta.times[frame])
    render_at(model, c2w, intr.scaled(16, 16), t, sources=sources, renderer=renderer)  # the one-off costs
    t0 = time.perf_counter()
    render_at(model, c2w, intr, t, sources=sources, renderer=renderer)
    return round((time.perf_counter() - t0) / (intr.width * intr.height / 1e6), 3)


def mean_colour_baseline(train_transforms: str | Path, views_transforms: str | Path) -> float:
    """PSNR of predicting every view as the mean colour of the training images: the floor to beat."""
    train = read_views(train_transforms)
    mean = np.mean([v["image"].reshape(-1, 3).mean(0) for v in train], 0)
    views = read_views(views_transforms)
    mse = np.mean([((v["image"] - mean) ** 2).mean() for v in views])
    return float(-10 * np.log10(mse))


def subject_sweep(model: NSFFModel, sources: SourceFrames, frames: int = 12, time: float = 0.5) -> dict | None:
    """The subject layer's presence along the default bullet sweep frozen at `time` (`subject.layer.sweep_presence`,
    `frames` views at the working size); None without a subject layer."""
    if sources.subject_layer is None:
        return None
    from nsff_core.shots import Shot, shot_path
    from nsff_core.subject.layer import sweep_presence

    meta = model.meta
    path = shot_path(Shot("bullet", frames=frames, time=time), meta.world_cameras(), meta.times, meta.intrinsics)
    c2w = torch.tensor(np.stack([meta.normalize(c) for c in path.c2w]), dtype=torch.float32, device=model.c2w.device)
    return sweep_presence(sources.subject_layer, c2w, path.intrinsics(0), time)

