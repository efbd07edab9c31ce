"""Novel views of a trained run: any camera, any time in [0, 1], four modes (design note section 6).

At a training frame's time a view is a plain render of the model. Between frames n and n+1 (t = n + r) it
is NSFF's splatting: the samples of frames n and n+1 are rendered from the target camera, dynamic samples
move by r times the forward flow (from n) and (1 - r) times the backward flow (from n+1), both sets are
splatted into the target view's depth layers, each layer is the two frames' mixed (1 - r) : r, and the layers
are composited front to back with one transmittance (official NSFF's `render_slowmo_bt`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nsff_core import rendering as vr
from nsff_core.baked_render import BakedRenderer
from nsff_core.cameras import Intrinsics
from nsff_core.checkpoints import latest_checkpoint, load_checkpoint
from nsff_core.config import RENDER_MODES, RENDERERS, Config
from nsff_core.images import write_mp4, write_rgb
from nsff_core.model import NSFFModel
from nsff_core.precision import use_bf16
from nsff_core.progress import Progress, silent
from nsff_core.rays import ndc_to_world, pixel_centres, project
from nsff_core.scene_data import SceneMeta
from nsff_core.sources import SourceFrames, ViewTexture
from nsff_core.subject.layer import composite

_ALPHA_MIN = 1e-4  # samples more transparent than this are not splatted (they add nothing visible)


RENDER_SAMPLES = (4, 256)  # the samples a ray a render may ask for


def pick_device(name: str = "auto") -> torch.device:
    """The torch device named `name`: "auto" is CUDA where there is a GPU, else the CPU; others as torch spells
    them (cpu, cuda:1)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def load_trained_model(run_dir: str | Path, device: str | torch.device = "cpu",
                       checkpoint: str | Path | None = None, render_samples: int = 0) -> NSFFModel:
    """The model of a run's newest checkpoint (or of `checkpoint`), in eval mode, on `device` (a name as
    `pick_device` takes it, "auto" included). render_samples: samples a ray for its renders (0: the run's own
    `model.render_samples`); fewer for a quick preview, more for a cleaner final render."""
    lo, hi = RENDER_SAMPLES
    if render_samples and not lo <= render_samples <= hi:
        raise ValueError(f"render samples must be {lo} to {hi} a ray (or 0: the run's own), not {render_samples}")
    path = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir)
    if path is None or not path.exists():
        raise FileNotFoundError(f"{run_dir} has no checkpoint yet: train it first (`bullettime train`)")
    state = load_checkpoint(path)
    cfg = Config.from_json(state["config"])
    if render_samples:
        cfg.model.render_samples = render_samples
    model = NSFFModel(cfg.model, SceneMeta.from_json(state["scene_meta"])).to(
        pick_device(device) if isinstance(device, str) else device)
    model.load_state_dict(state["model"])
    model.amp = use_bf16(cfg.train.amp, model.c2w.device)
    model.step = int(state["step"])
    return model.eval()


def _by_chunks(model: NSFFModel, c2w: torch.Tensor, intr: Intrinsics, chunk: int, render
               ) -> dict[str, torch.Tensor]:
    """Every pixel's ray through `render` (NDCRays -> {name: [R, ...]}), `chunk` rays at a time; returns
    {name: [H, W, ...]}."""
    uv = pixel_centres(intr.width, intr.height, c2w.device)
    parts: dict[str, list] = {}
    for k in range(0, uv.shape[0], chunk):
        rays = model.ndc_rays(c2w, uv[k:k + chunk], intr.fx, intr.fy, intr.cx, intr.cy)
        for name, val in render(rays).items():
            parts.setdefault(name, []).append(val)
    return {k: torch.cat(v).reshape(intr.height, intr.width, -1).squeeze(-1) for k, v in parts.items()}


@torch.no_grad()
def render_image(model: NSFFModel, c2w: torch.Tensor, intr: Intrinsics, field_t: float, chunk: int = 4096
                 ) -> dict[str, torch.Tensor]:
    """Plain render at one field time. c2w: [4, 4] normalised camera. Returns rgb, rgb_static, rgb_dynamic
    [H, W, 3] and depth, depth_static [H, W] (NDC ray parameter: 0 at the near plane, 1 at infinity)."""
    return _by_chunks(model, c2w, intr, chunk, lambda rays: model.render_rays(rays, field_t))


@torch.no_grad()
def render_frame(model: NSFFModel, c2w: torch.Tensor, intr: Intrinsics, field_t: float, mode: str = "full",
                 chunk: int = 8192, texture: ViewTexture | None = None) -> dict[str, torch.Tensor]:
    """One output of a plain render at one field time, with early ray termination (NSFFModel.render_mode):
    rgb [H, W, 3] and depth [H, W] of the blended render (full) or of the static or dynamic field alone; with
    `texture` (the view's, at this frame's time) each layer's colour is drawn from the source frames."""
    if texture is None:
        return _by_chunks(model, c2w, intr, chunk, lambda rays: model.render_mode(rays, field_t, mode))

    def textured(rays):
        out = model.render_mode(rays, field_t, mode, layers=texture.cfg.surface_band)
        return {"rgb": texture.shade(rays, out), "depth": out["depth"],
                "z": _view_depth(model, c2w, rays, out["depth"])}
    return _by_chunks(model, c2w, intr, chunk, textured)


def _view_depth(model: NSFFModel, c2w: torch.Tensor, rays, s: torch.Tensor) -> torch.Tensor:
    """The view-axis depth [R] (normalised world units) of camera c2w [4, 4] of the points at s [R] (NDC) along
    its rays."""
    X = ndc_to_world(rays.origins + s[:, None] * rays.directions, model.meta.ndc)
    return -((X - c2w[:3, 3]) @ c2w[:3, :3])[:, 2]


@torch.no_grad()
def render_splatted(model: NSFFModel, c2w: torch.Tensor, intr: Intrinsics, n: int, r: float, mode: str,
                    chunk: int = 4096, texture: ViewTexture | None = None) -> torch.Tensor:
    """The view at time n + r (0 < r < 1) by scene-flow splatting; returns [H, W, 3] (mode full / dynamic /
    depth). Samples are splatted into S depth layers (one per sample index for even samples), the frames'
    layers mixed and composited with the blended rule, so at r -> 0 (or 1) this is the plain render of frame n
    (or n + 1). With `texture` (mode full / dynamic) each frame's static and dynamic layer along a ray takes its
    colour from the source frames before it moves, as `render_frame` colours it at a frame's time."""
    meta = model.meta
    t0, t1 = SceneMeta.field_time(meta.times[n]), SceneMeta.field_time(meta.times[n + 1])
    uv = pixel_centres(intr.width, intr.height, c2w.device)
    S, HW = model.render_samples, intr.width * intr.height
    layers = [torch.zeros(S, HW, 5, device=c2w.device) for _ in range(2)]  # the images at frames n and n + 1
    texture = texture if mode != "depth" else None

    def to_pixels(x_ndc):
        return project(ndc_to_world(x_ndc, meta.ndc), c2w, intr.fx, intr.fy, intr.cx, intr.cy)

    for k in range(0, uv.shape[0], chunk):
        rays = model.ndc_rays(c2w, uv[k:k + chunk], intr.fx, intr.fy, intr.cx, intr.cy)
        rs = model.sample_rays(rays, t0, perturb=False, samples=S)
        v = rs.static.blend
        dy1 = model.query_dynamic(rs.points, t1, rays.viewdirs, 0.0)
        # one layer per 1/S of NDC depth: sample k's own layer for even samples, and a proposal's samples,
        # which crowd near surfaces, stay depth-ordered across rays
        index = (rs.s * S).long().clamp(0, S - 1)
        depth_value = (1.0 - rs.s)[..., None].expand(*rs.s.shape, 3)  # disparity-like, for mode "depth"
        share = v if mode != "dynamic" else torch.ones_like(v)  # the dynamic-only render ignores the blend
        frames = ((n, rs.points + r * rs.dynamic.flow_fwd, rs.alpha_dynamic, rs.dynamic.rgb),
                  (n + 1, rs.points + (1 - r) * dy1.flow_bwd, vr.alpha_from_density(dy1.sigma, rs.delta), dy1.rgb))
        for buf, (f, pts, alpha_dy, rgb) in zip(layers, frames):
            a_st, a_dy = rs.alpha_static * (1 - v), alpha_dy * share
            rgb_st = rs.static.rgb
            if texture is not None:  # each layer's colour as this frame's plain render would texture it
                w_st, w_dy = vr.blended_weights(rs.alpha_static, alpha_dy, v) if mode != "dynamic" else \
                    (None, vr.composite(a_dy, rgb)[1])
                rgb = texture.layer_colours(rays, rs.s, w_dy, rgb, f)
                if mode != "dynamic":
                    rgb_st = texture.layer_colours(rays, rs.s, w_st, rgb_st, None)
            sets = [(pts, a_dy, rgb, False)]
            if mode != "dynamic":
                sets.append((rs.points, a_st, rgb_st, True))
            for p, a, c, is_static in sets:
                px, z = to_pixels(p)
                keep = (a > _ALPHA_MIN) & (z > 0)  # moved samples behind the camera must not splat mirrored
                c = depth_value if mode == "depth" else c
                vr.splat_to_layers(buf, px[keep], index[keep], a[keep], c[keep], intr.width, is_static)
    # the two frames' layers mixed (1 - r) : r and composited with one transmittance (official NSFF)
    return vr.composite_layers(torch.stack(layers), intr.width, torch.tensor([1 - r, r]))[0]


def frame_interval(times: np.ndarray, t: float) -> tuple[int, float]:
    """(n, r) with t = times[n] + r (times[n+1] - times[n]); r == 0 exactly at (or outside) a frame time."""
    t = float(np.clip(t, times[0], times[-1]))
    near = np.abs(times - t) < 1e-6
    if near.any():
        return int(np.argmax(near)), 0.0
    n = int(np.searchsorted(times, t) - 1)
    return n, float((t - times[n]) / (times[n + 1] - times[n]))


@torch.no_grad()
def render_view(model: NSFFModel, c2w_world: np.ndarray, intr: Intrinsics, time: float, mode: str = "full",
                chunk: int = 4096, sources: SourceFrames | None = None, renderer: str = "ray-marched") -> np.ndarray:
    """One view: c2w_world [4, 4] in the frame of the scene's transforms.json, time in [0, 1] -> [H, W, 3] float
    in [0, 1], as `render_at` renders it."""
    c2w = torch.tensor(model.meta.normalize(c2w_world), dtype=torch.float32, device=model.c2w.device)
    return render_at(model, c2w, intr, time, mode, chunk, sources, renderer).cpu().numpy()


@torch.no_grad()
def render_at(model: NSFFModel, c2w: torch.Tensor, intr: Intrinsics, time: float, mode: str = "full",
              chunk: int = 4096, sources: SourceFrames | None = None, renderer: str = "ray-marched") -> torch.Tensor:
    """One view at the normalised camera c2w [4, 4], time in [0, 1] -> [H, W, 3] in [0, 1]: the blended render
    (full), the static field alone (static: dynamic objects removed), the dynamic field alone (dynamic), or
    disparity 1 - s (depth: near bright). With `sources` (the run's `SourceFrames`) the colours of full, static
    and dynamic are drawn from the source frames where they see the surface (a textured render), the fields'
    elsewhere; where the sources have a subject layer, a full render is the textured render at the nearest
    frame's time with the subject drawn from its own frame over it, at its placed depth. `renderer` (RENDERERS, as
    `shot_renderer` resolves it): rasterised draws a textured full render from the run's baked geometry instead of
    the fields (`baked_render`)."""
    if mode not in RENDER_MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(RENDER_MODES)}")
    if shot_renderer(renderer, mode, sources) == "rasterised":
        return BakedRenderer.of(sources).render(c2w, intr, time)["rgb"]
    n, r = frame_interval(model.meta.times, time)
    if mode == "full" and sources is not None and sources.subject_layer is not None:
        return _with_subject(model, c2w, intr, time, n, r, chunk, sources)
    if mode == "static":
        r = 0.0  # the static field does not change with time
    texture = ViewTexture(sources, c2w, intr.height, n, r) if sources is not None and mode != "depth" else None
    if r == 0.0:
        out = render_frame(model, c2w, intr, SceneMeta.field_time(model.meta.times[n]),
                           "full" if mode == "depth" else mode, chunk, texture)
        img = (1 - out["depth"])[..., None].expand(-1, -1, 3) if mode == "depth" else out["rgb"]
    else:
        img = render_splatted(model, c2w, intr, n, r, mode, chunk, texture)
    return img.clamp(0, 1)


def shot_renderer(renderer: str, mode: str, sources: SourceFrames | None) -> str:
    """The renderer (one of RENDERERS) a render asked for with `renderer` is drawn by: a field-only render and
    the static, dynamic and depth modes are ray-marched whatever was asked."""
    if renderer not in RENDERERS:
        raise ValueError(f"unknown renderer {renderer!r}; choose one of {', '.join(RENDERERS)}")
    return renderer if mode == "full" and sources is not None else "ray-marched"


def _with_subject(model: NSFFModel, c2w: torch.Tensor, intr: Intrinsics, time: float, n: int, r: float,
                  chunk: int, sources: SourceFrames) -> torch.Tensor:
    """The textured render of the view at the frame nearest `time` (frame n and the share r of the way to n + 1)
    with the subject layer at `time` depth-composited over it -> [H, W, 3]. The base is the full render, static
    and dynamic fields both: over the static one alone the whole frame lost 0.2-0.3 dB outside the subject
    (what the dynamic field holds besides it: shadows, the other movers), and the subject's own pixels lost too
    (docs/subject.md, stop 53)."""
    n = n + 1 if r >= 0.5 else n
    texture = ViewTexture(sources, c2w, intr.height, n, 0.0)
    base = render_frame(model, c2w, intr, SceneMeta.field_time(model.meta.times[n]), "full", chunk, texture)
    layer = sources.subject_layer
    rgb, alpha, depth = layer.draw(c2w, intr, time, full=sources.has_full_for(intr.height))
    return composite(base["rgb"], base["z"], rgb, alpha, depth, layer.cfg.occlusion_tolerance).clamp(0, 1)


@dataclass
class PathRender:
    frames: list[Path]
    video: Path


def render_path(model: NSFFModel, path, out_dir: str | Path, mode: str = "full", chunk: int = 4096,
                progress: Progress = silent, sources: SourceFrames | None = None,
                renderer: str = RENDERERS[0]) -> PathRender:
    """Render a `camera_paths.CameraPath` into out_dir/frames/NNNNN.png and out_dir/video.mp4 (H.264), textured
    from `sources` when given, by `renderer` (`render_view`)."""
    out_dir = Path(out_dir)
    frames = []

    def rendered():  # each frame goes to the encoder as it is made: ffmpeg encodes beside the renders
        for i in range(len(path)):
            img = render_view(model, path.c2w[i], path.intrinsics(i), float(path.times[i]), mode, chunk, sources,
                              renderer)
            p = out_dir / "frames" / f"{i:05d}.png"
            write_rgb(p, img)
            frames.append(p)
            progress("render", (i + 1) / len(path), f"frame {i + 1}/{len(path)}")
            yield img

    video = write_mp4(out_dir / "video.mp4", rendered(), path.fps)
    return PathRender(frames, video)
