"""Does the moving subject survive? Figures on the movers' own pixels of the synthetic scene (issue 19):

    .venv/bin/python bench/subject.py train --minutes 6 [--preset rfct-fast] [--set KEY=VALUE ...] [--tag T]
    .venv/bin/python bench/subject.py eval RUN [RUN ...] [--sheet]
    .venv/bin/python bench/subject.py probe RUN          # what each part of the model does at the movers' pixels
    .venv/bin/python bench/subject.py lowpass RUN [RUN ...]   # the movers' render: blurred in time or in space?
    .venv/bin/python bench/subject.py sheet RUN --out sheet.png [--time 0.5]   # a real clip's frozen moment
    .venv/bin/python bench/subject.py ablate [--seeds 0,1,2] [--variants color,klr,...]  # issue 19's item 2
    .venv/bin/python bench/subject.py order RUN [RUN ...]   # any run: does its mover lie behind the static scene?
    .venv/bin/python bench/subject.py tracking RUN [RUN ...]   # a deformed field: is each mover one canonical place?
    .venv/bin/python bench/subject.py slowmo RUN [RUN ...]   # slowed time: half-way between frames, splatted

`train` trains a preset on the sharp (or `--blur`) synthetic scene of bench/scenes.py (known poses) for
`--minutes` of wall time or `--steps`, then evaluates it as `eval` does. `eval` prints, per run, PSNR on the
whole frame, on the static pixels and on the movers' pixels (the generator's exact masks, `gt/NAME.npz`) for
the held-out views (same times, other angles) and the frozen-time orbit, the dynamic-only render on the
movers' pixels, and the static-only render on the static pixels; `--sheet` writes a contact sheet per run
(ground truth | full | dynamic-only | static-only at four orbit views, the movers outlined) beside it.
`probe` looks at the rays of the movers' pixels in four training views: where the dynamic field puts its
weight against the true depth, the blend weight v there, the share of the movers' samples that L_dy's flow
threshold calls static, and how much of the proposal's histogram lies on the true surface.
`sheet` is for any run (a real clip has no ground truth): the moment `--time` frozen, seen from four captured
cameras around it (within 8 frames), rows of the captured frame nearest that time | full | dynamic-only |
static-only.
`ablate` trains rfct-fast on the blurred set (3000 steps, one thread, `--jobs` at a time) with each of the
dynamic path's faithful forms undone alone (`ABLATION`), over the seeds, and prints the movers' columns per
variant; a run already under bench/out/subject/ with the same tag and step count is used again, not retrained
(`--table`: train nothing, print what there is).
`order` works on any run, a real clip's too: at the motion-mask pixels of four training frames, the share of
those where the dynamic-only render is opaque (> 0.5) whose depth lies more than 0.02 NDC behind the static-only
render's (a mover hidden behind what it should occlude), with both renders' median depths.
Runs are kept under bench/out/subject/.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import OUT as BENCH_OUT  # noqa: E402
from scenes import SYNTHETIC_RUN, masked_psnr, synthetic_scenes, view_set  # noqa: E402

OUT = BENCH_OUT / "subject"

# Issue 19, item 2: each change that made the dynamic path faithful to NSFF / Deblur-NeRF, undone alone (the
# form this code had before it). "base" is the preset as it is.
ABLATION = {
    "base": [],
    "color": ["loss.blurred_terms=color"],  # only L_cb through the blur kernel
    "klr": ["model.kernel.lr={train_lr}"],  # the kernel in the fields' group, at train.lr, not Deblur-NeRF's
    "dssamp": ["loss.ds_window_unit=samples"],  # L_Ds's window a share of the samples (1 of 8), not of depth
    "wref": ["loss.pho_weights=reference"],  # W_{j->i} from the reference ray's weights, not the warped render's
    "phomean": ["loss.pho_neighbours=mean"],  # L_pho one mean over both neighbours, not the sum of the two
}


def subject_figures(model, capture: Path) -> dict:
    """PSNR of the whole frame / static pixels / movers' pixels on the held-out views and the orbit, of the
    dynamic-only render on the movers, and of the static-only render on the static pixels (means over views)."""
    from nsff_core.novel_views import render_view

    out = {}
    for name in ("held_out", "orbit"):
        rows = []
        for v in view_set(capture, name):
            mov = v["dynamic"]
            full = render_view(model, v["c2w"], v["intrinsics"], v["time"], "full")
            dyn = render_view(model, v["c2w"], v["intrinsics"], v["time"], "dynamic")
            row = [masked_psnr(full, v["image"], np.ones_like(mov)), masked_psnr(full, v["image"], ~mov),
                   masked_psnr(full, v["image"], mov), masked_psnr(dyn, v["image"], mov)]
            if name == "held_out":
                static_ref = np.asarray(v["image"])
                st = render_view(model, v["c2w"], v["intrinsics"], v["time"], "static")
                row.append(masked_psnr(st, static_ref, ~mov))
            rows.append(row)
        m = np.nanmean(np.array(rows), 0)
        out[name] = {"psnr": m[0], "static_px": m[1], "movers_px": m[2], "dynamic_only_movers_px": m[3]}
        if name == "held_out":
            out[name]["static_only_static_px"] = m[4]
    return out


def contact_sheet(model, capture: Path, path: Path, views: int = 4) -> Path:
    """A PNG grid: rows are `views` orbit views, columns ground truth | full | dynamic-only | static-only; the
    movers' true outline is drawn in magenta on every cell."""
    from nsff_core.images import write_rgb
    from nsff_core.novel_views import render_view

    orbit = view_set(capture, "orbit")
    picks = np.linspace(0, len(orbit) - 1, views).round().astype(int)
    rows = []
    for k in picks:
        v = orbit[k]
        cells = [v["image"]] + [render_view(model, v["c2w"], v["intrinsics"], v["time"], m)
                                for m in ("full", "dynamic", "static")]
        rows.append(outlined_row(cells, v["dynamic"]))
    write_rgb(path, np.concatenate(rows, 0))
    return path


def outlined_row(cells: list, movers) -> "np.ndarray":
    """Images [H, W, 3] side by side, each with the movers' outline (mask [H, W]) drawn in magenta on a copy."""
    import cv2

    edge = cv2.morphologyEx(movers.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    out = []
    for c in cells:
        c = c.copy()
        c[edge] = (1.0, 0.0, 1.0)
        out.append(np.pad(c, ((2, 2), (2, 2), (0, 0)), constant_values=1.0))
    return np.concatenate(out, 1)


def frozen_sheet(run: Path, path: Path, time: float, views: int = 4, spread: int = 8, cells=None) -> Path:
    """A run's frozen moment at `time`, seen from `views` captured cameras within `spread` frames of it (inside
    what was seen: the bullet preset's sweep can leave the capture, issue 20); each a row of the captured frame
    nearest `time` | full | dynamic-only | static-only, or | what `cells(model, c2w, intr, time)` returns."""
    from nsff_core.files import read_json
    from nsff_core.images import read_rgb, write_rgb
    from nsff_core.novel_views import load_trained_model, render_view

    model = load_trained_model(run)
    cells = cells or (lambda model, c2w, intr, t: [render_view(model, c2w, intr, t, m)
                                                   for m in ("full", "dynamic", "static")])
    meta = model.meta
    k = int(np.argmin(np.abs(meta.times - time)))
    picks = np.clip(np.linspace(k - spread, k + spread, views).round().astype(int), 0, len(meta.times) - 1)
    scene = Path(read_json(run / "run.json")["scene"])
    captured = read_rgb(scene / "images" / f"{meta.names[k]}.png").astype(np.float32) / 255
    cams = meta.world_cameras()
    rows = []
    for i in picks:
        row = [captured] + cells(model, cams[i], meta.intrinsics, float(meta.times[k]))
        rows.append(np.concatenate([np.pad(c, ((2, 2), (2, 2), (0, 0)), constant_values=1.0) for c in row], 1))
    write_rgb(path, np.concatenate(rows, 0))
    return path


def _true_ndc_depth(model, c2w: torch.Tensor, intr, uv: torch.Tensor, depth: torch.Tensor):
    """NDC ray parameter s [R] of the true surface at view-axis depth [R] (world units of transforms.json)."""
    from nsff_core.rays import camera_rays, to_ndc, world_to_ndc

    o, d = camera_rays(c2w, intr.fx, intr.fy, intr.cx, intr.cy, uv)
    x = o + (depth * model.meta.normalization["scale"])[:, None] * d  # d has camera-z -1: t is view-axis depth
    o_ndc, d_ndc = to_ndc(o, d, model.meta.ndc)
    return (world_to_ndc(x, model.meta.ndc)[:, 2] - o_ndc[:, 2]) / d_ndc[:, 2].clamp_min(1e-9)


def _world_to_model_ndc(model, xw: np.ndarray) -> torch.Tensor:
    """Points [..., 3] in the capture's world (transforms.json) -> the model's NDC [..., 3] (its normalisation)."""
    import torch

    from nsff_core.rays import world_to_ndc

    norm = model.meta.normalization
    A_inv = np.linalg.inv(np.asarray(norm["average_pose"]))
    x = xw @ A_inv[:3, :3].T + A_inv[:3, 3]
    return world_to_ndc(torch.from_numpy(x * norm["scale"]).float(), model.meta.ndc)


def _true_flow_ndc(model, capture: Path, c2w, intr, uv, depth: np.ndarray, times: np.ndarray, i: int
                   ) -> np.ndarray:
    """max(|f_prev|, |f_post|) [R] of the true surface points of frame i's pixels uv, in the model's NDC: each
    point moves with the nearest mover of the generator's set between the frame times."""
    import torch

    from nsff_core.files import read_json
    from nsff_core.rays import camera_rays
    from nsff_core.synthetic.scene import scene_set

    cfg = read_json(capture / "meta.json")["config"]
    movers = [sp for sp in scene_set(cfg.get("set", "room"), cfg["texture_detail"]).spheres if sp.dynamic]
    o, d = camera_rays(c2w, intr.fx, intr.fy, intr.cx, intr.cy, uv)
    x = (o + torch.from_numpy(depth * model.meta.normalization["scale"]).float()[:, None] * d).numpy()
    norm = model.meta.normalization
    A, scale = np.asarray(norm["average_pose"]), norm["scale"]
    xw = (A[:3, :3] @ (x / scale).T).T + A[:3, 3]  # the normalised frame -> the capture's world
    centres = np.stack([sp.center_at(times[i]) for sp in movers])
    k = np.argmin(np.linalg.norm(xw[:, None] - centres[None], axis=-1), 1)
    ref = _world_to_model_ndc(model, xw)
    mags = []
    for j in (max(i - 1, 0), min(i + 1, len(times) - 1)):
        moved = xw + np.stack([sp.center_at(times[j]) for sp in movers])[k] - centres[k]
        mags.append((_world_to_model_ndc(model, moved) - ref).norm(dim=-1).numpy())
    return np.maximum(*mags)


def probe(model, capture: Path, scene: Path, threshold: float, frames: int = 4, band: float = 0.02) -> dict:
    """At the movers' pixels of `frames` training views (their own times): mean |s_dyn - s_true| of the
    dynamic-only render's depth (NDC), the median spread of the blended weights along the ray about their mean
    depth (NDC; a static surface's is about one sample interval), the dynamic-only render's and the full
    render's PSNR there, the
    weighted mean blend v, the share of the dynamic weight within `band` of the true surface, the share of the
    samples within `band` of the true surface that L_dy's threshold calls static, and the proposal's mass
    within `band` of the surface."""
    import torch

    from nsff_core import rendering as vr
    from nsff_core.files import read_json
    from nsff_core.scene_data import SceneMeta

    tf = read_json(scene / "transforms.json")
    thr = threshold
    N = len(tf["frames"])
    rows = []
    intr = model.meta.intrinsics
    for i in np.linspace(0, N - 1, frames + 2).round().astype(int)[1:-1]:
        src = tf["frames"][i]["frame_index"] if "frame_index" in tf["frames"][i] else i
        gt = np.load(capture / "train" / "gt" / f"{src:05d}.npz")
        mov = gt["dynamic"]
        rr, cc = np.nonzero(mov)
        uv = torch.from_numpy(np.stack([cc, rr], -1)).float() + 0.5
        c2w = model.c2w[i]
        with torch.no_grad():
            rays = model.ndc_rays(c2w, uv, intr.fx, intr.fy, intr.cx, intr.cy)
            t = SceneMeta.field_time(model.meta.times[i])
            rs = model.sample_rays(rays, t, perturb=False, samples=model.render_samples)
            rgb, w_st, w_dy = vr.blended_composite(rs.alpha_static, rs.static.rgb, rs.alpha_dynamic, rs.dynamic.rgb,
                                                   rs.static.blend)
            rgb_dy, w_dyo = vr.composite(rs.alpha_dynamic, rs.dynamic.rgb)
            s_true = _true_ndc_depth(model, c2w, intr, uv, torch.from_numpy(gt["depth"][rr, cc]).float())
            near = (rs.s - s_true[:, None]).abs() <= band
            target = torch.from_numpy(read_rgb_float(scene / tf["frames"][i]["file_path"])[rr, cc])
            mag = torch.maximum(rs.dynamic.flow_fwd.norm(dim=-1), rs.dynamic.flow_bwd.norm(dim=-1))
            s_dyn = vr.expected_value(w_dyo, rs.s)
            w_all = w_st + w_dy  # how far the blended weight spreads along the ray about its mean (a smear in depth)
            s_mean = vr.opacity_normalised(w_all, rs.s)
            spread = vr.opacity_normalised(w_all, (rs.s - s_mean[:, None]) ** 2).sqrt()
            hist = rs.histogram if rs.histogram is not None else \
                model.ray_depths(rays, t, model.render_samples, perturb=False)[1]
            prop_near = float("nan")
            if hist is not None:
                edges, wts = hist
                mid = (edges[:, 1:] + edges[:, :-1]) / 2
                prop_near = float((wts * ((mid - s_true[:, None]).abs() <= band)).sum(-1).mean()
                                  / wts.sum(-1).mean().clamp_min(1e-9))
            # the field's flow at the true surface points, and the true scene flow there (NDC, per frame)
            x_true = rays.origins + s_true[:, None] * rays.directions
            at = model.query_dynamic(x_true[:, None], t, rays.viewdirs, 0.0)
            pred_mag = torch.maximum(at.flow_fwd[:, 0].norm(dim=-1), at.flow_bwd[:, 0].norm(dim=-1))
            true_mag = _true_flow_ndc(model, capture, c2w, intr, uv, gt["depth"][rr, cc], model.meta.times, i)
            rows.append({
                "frame": int(i), "pixels": int(len(rr)),
                "true_flow_ndc": float(true_mag.mean()), "true_flow_below_thr": float((true_mag <= thr).mean()),
                "pred_flow_ndc": float(pred_mag.mean()), "pred_flow_below_thr": float((pred_mag <= thr).float().mean()),
                "dyn_sigma_at_surface": float(at.sigma.mean()), "blend_v_at_surface": float(
                    model.query_static(x_true[:, None], rays.viewdirs, 0.0).blend.mean()),
                "depth_err_ndc": float((s_dyn - s_true).abs().mean()),
                "depth_spread_ndc": float(spread.median()),
                "psnr_full": float(-10 * torch.log10(((rgb - target) ** 2).mean())),
                "psnr_dynamic_only": float(-10 * torch.log10(((rgb_dy - target) ** 2).mean())),
                "blend_v": float((w_dyo * rs.static.blend).sum() / w_dyo.sum().clamp_min(1e-9)),
                "dyn_weight_on_surface": float((w_dyo * near).sum() / w_dyo.sum().clamp_min(1e-9)),
                "dy_suppressed_share": float(((mag <= thr) & near).sum() / near.sum().clamp_min(1)),
                "samples_on_surface": float(near.float().sum(-1).mean()),
                "proposal_mass_on_surface": prop_near,
                "static_weight_share": float(w_st.sum() / (w_st.sum() + w_dy.sum()).clamp_min(1e-9)),
            })
    return {"step": model.step, "threshold": thr, "frames": rows}


def lowpass(model, capture: Path, scene: Path, frames=(10, 14, 21)) -> dict:
    """Is the movers' render blurred in time or in space? At training frames (their own camera and time):
    PSNR on the movers' pixels against the truth, against the truth averaged over +-0.5, 1 and 2 frames (5
    instants, same camera: what a field smeared in time would match) and against the truth blurred by a
    Gaussian of 1, 2 and 3 pixels (what a low-passed field would match), means over the frames."""
    import cv2

    from nsff_core.files import read_json
    from nsff_core.novel_views import render_view
    from nsff_core.synthetic.capture import SyntheticConfig, arc_pose, frame_theta, frame_time, intrinsics
    from nsff_core.synthetic.scene import render, scene_set

    meta = read_json(capture / "meta.json")["config"]
    cfg = SyntheticConfig(**meta)
    world, intr = scene_set(cfg.set, cfg.texture_detail), intrinsics(cfg)
    tf = read_json(scene / "transforms.json")
    rows = []
    for i in frames:
        fr = tf["frames"][i]
        pred = render_view(model, np.array(fr["transform_matrix"]), model.meta.intrinsics, model.meta.times[i])
        mov = np.load(capture / "train" / "gt" / f"{fr.get('frame_index', i):05d}.npz")["dynamic"]
        pose = arc_pose(cfg, frame_theta(cfg, i))

        def psnr(truth):
            return float(-10 * np.log10(((pred - truth) ** 2)[mov].mean()))
        truth = render(world, pose, intr, frame_time(cfg, i)).astype(np.float32)
        row = [psnr(truth)]
        for half in (0.5, 1, 2):
            row.append(psnr(np.mean([render(world, pose, intr, frame_time(cfg, u))
                                     for u in np.linspace(i - half, i + half, 5)], 0)))
        row += [psnr(cv2.GaussianBlur(truth, (0, 0), sigma)) for sigma in (1, 2, 3)]
        rows.append(row)
    m = np.mean(rows, 0)
    return {"truth": m[0], "time_averaged_0.5_1_2": list(m[1:4]), "blurred_1_2_3px": list(m[4:7])}


def depth_order(run: Path, frames: int = 4, pixels: int = 3000, margin: float = 0.02) -> list[dict]:
    """Per training frame: the motion-mask pixels (up to `pixels`, a fixed random choice) where the dynamic-only
    render is opaque, the share of them whose dynamic depth (opacity-normalised, NDC) lies more than `margin`
    behind the static-only render's, and the two medians."""
    import torch

    from nsff_core import rendering as vr
    from nsff_core.files import read_json
    from nsff_core.images import read_mask
    from nsff_core.novel_views import load_trained_model
    from nsff_core.scene_data import SceneMeta

    model = load_trained_model(run)
    scene = Path(read_json(run / "run.json")["scene"])
    tf = read_json(scene / "transforms.json")
    intr, rows = model.meta.intrinsics, []
    for i in np.linspace(0, len(tf["frames"]) - 1, frames + 2).round().astype(int)[1:-1]:
        rr, cc = np.nonzero(read_mask(scene / "masks" / f"{Path(tf['frames'][i]['file_path']).stem}.png"))
        pick = np.random.default_rng(0).choice(len(rr), min(pixels, len(rr)), replace=False)
        uv = torch.from_numpy(np.stack([cc[pick], rr[pick]], -1)).float() + 0.5
        with torch.no_grad():
            rays = model.ndc_rays(model.c2w[i], uv, intr.fx, intr.fy, intr.cx, intr.cy)
            rs = model.sample_rays(rays, SceneMeta.field_time(model.meta.times[i]), perturb=False,
                                   samples=model.render_samples)
            w_dy = vr.composite(rs.alpha_dynamic, rs.dynamic.rgb)[1]
            w_st = vr.composite(rs.alpha_static, rs.static.rgb)[1]
            s_dy, s_st = (vr.opacity_normalised(w, rs.s) for w in (w_dy, w_st))
            opaque = w_dy.sum(-1) > 0.5
        rows.append({"frame": int(i), "opaque_px": int(opaque.sum()),
                     "behind_static": round(float(((s_dy > s_st + margin) & opaque).sum()
                                                  / opaque.sum().clamp_min(1)), 4),
                     "median_s_dynamic": round(float(s_dy[opaque].median()), 3),
                     "median_s_static": round(float(s_st[opaque].median()), 3)})
    return rows


def tracking(model, capture: Path) -> list[float]:
    """A deformed field's grip on the motion, per mover: 1 - spread of its surface points' canonical points over
    the training times / spread of those points themselves (mean distance to their mean over time, NDC; 48
    points of the hemisphere that faces the cameras, moving with the centre as the texture does). 1: the
    deformation brings each point of the mover to one canonical place at every time; 0: the canonical space moves
    as much as the mover; below 0: it scatters them."""
    import torch

    from nsff_core.files import read_json
    from nsff_core.synthetic.scene import scene_set

    cfg = read_json(capture / "meta.json")["config"]
    times = np.asarray(model.meta.times)
    shares = []
    u = np.random.default_rng(0).normal(size=(48, 3))
    u[:, 2] = np.abs(u[:, 2]) + 0.3  # the cameras look down -z from z ~ 0: the side facing +z is the one seen
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for sp in (s for s in scene_set(cfg.get("set", "room"), cfg["texture_detail"]).spheres if s.dynamic):
        xw = (np.stack([sp.center_at(t) for t in times])[:, None] + sp.radius * u[None]).reshape(-1, 3)  # [T*P, 3]
        x = _world_to_model_ndc(model, xw).reshape(len(times), len(u), 3)
        with torch.no_grad():
            c = model.dynamic.canonical_of(x, model.field_times[:, None].expand(len(times), len(u)))
        spread = lambda p: (p - p.mean(0)).norm(dim=-1).mean().item()  # noqa: E731  [T, P, 3] over T
        shares.append(1.0 - spread(c) / spread(x))
    return shares


def slowmo(model, capture: Path, frames=(7, 14, 21, 28), r: float = 0.5) -> dict:
    """Slowed time: each training frame n's view at time n + r from the camera the arc has reached by then (what
    fractional-time splatting renders with the field's scene flows), against the generator's truth at that
    instant: PSNR of the whole frame and of its movers' pixels, per frame."""
    from nsff_core.files import read_json
    from nsff_core.novel_views import render_view
    from nsff_core.synthetic.capture import SyntheticConfig, _view, arc_pose, frame_theta, frame_time, intrinsics
    from nsff_core.synthetic.scene import scene_set

    cfg = SyntheticConfig(**{k: v for k, v in read_json(capture / "meta.json")["config"].items()
                             if k in SyntheticConfig.__dataclass_fields__})
    intr, scene = intrinsics(cfg), scene_set(cfg.set, cfg.texture_detail)
    out = {"frame": [], "psnr": [], "movers_px": []}
    for n in frames:
        c2w, t = arc_pose(cfg, frame_theta(cfg, n + r)), frame_time(cfg, n + r)
        truth = _view(scene, intr, c2w, t, truth=True)
        img = render_view(model, c2w, intr, t, "full")
        out["frame"].append(n + r)
        out["psnr"].append(masked_psnr(img, truth["image"], np.ones_like(truth["dynamic"])))
        out["movers_px"].append(masked_psnr(img, truth["image"], truth["dynamic"]))
    return out


def read_rgb_float(path: Path) -> np.ndarray:
    from nsff_core.images import read_rgb
    return read_rgb(path).astype(np.float32) / 255.0


def train(args) -> Path:
    import torch

    from nsff_core.config import apply_overrides, preset
    from nsff_core.trainer import Trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    scenes = synthetic_scenes()
    cfg = apply_overrides(preset(args.preset), [*SYNTHETIC_RUN, "train.preview_every=1000000000", *args.set])
    run = OUT / f"{args.preset}_{args.tag or 'base'}_{time.strftime('%Y%m%d-%H%M%S')}"
    t0 = time.perf_counter()
    trainer = Trainer(args.scene or scenes["blur" if args.blur else "sharp"], run, cfg)
    result = trainer.train(steps=args.steps or None, minutes=args.minutes or None)
    print(f"{run.name}: {result.step} steps in {time.perf_counter() - t0:.0f} s", flush=True)
    return run


def report(run: Path, sheet: bool) -> dict:
    from nsff_core.novel_views import load_trained_model

    capture = synthetic_scenes()["capture"]
    model = load_trained_model(run)
    fig = {"run": run.name, "step": model.step, **subject_figures(model, capture)}
    (run / "subject.json").write_text(json.dumps(fig, indent=1))
    if sheet:
        contact_sheet(model, capture, run / "subject_sheet.png")
    h, o = fig["held_out"], fig["orbit"]
    print(f"| {run.name} | {model.step} | {h['psnr']:.2f} | {h['static_px']:.2f} | {h['movers_px']:.2f} | "
          f"{h['dynamic_only_movers_px']:.2f} | {o['psnr']:.2f} | {o['movers_px']:.2f} | "
          f"{o['dynamic_only_movers_px']:.2f} | {h['static_only_static_px']:.2f} |", flush=True)
    return fig


def ablate(a) -> None:
    """Train what `ABLATION` x seeds lacks (subprocesses, `a.jobs` at a time), then print the table."""
    def done(tag: str) -> Path | None:
        for run in sorted(OUT.glob(f"{a.preset}_{tag}_2*"), reverse=True):
            f = run / "subject.json"
            if f.exists() and json.loads(f.read_text())["step"] == a.steps:
                return run
        return None

    from nsff_core.config import preset

    train_lr = preset(a.preset).train.lr
    overrides = {v: [o.format(train_lr=train_lr) for o in ABLATION[v]] for v in a.variants}
    todo = [] if a.table else [(v, s) for s in a.seeds for v in a.variants if done(f"abl_{v}_s{s}") is None]

    def one(job):
        v, s = job
        cmd = [sys.executable, __file__, "train", "--preset", a.preset, "--blur", "--steps", str(a.steps),
               "--threads", "1", "--tag", f"abl_{v}_s{s}", "--set", f"train.seed={s}",
               *[x for o in overrides[v] for x in ("--set", o)]]
        r = subprocess.run(cmd, capture_output=True, text=True)
        print(f"{v} seed {s}: rc {r.returncode}", flush=True)
        if r.returncode:
            print(r.stdout[-2000:], r.stderr[-2000:], flush=True)

    with ThreadPoolExecutor(a.jobs) as ex:
        list(ex.map(one, todo))
    cols = (("held_out", "psnr"), ("held_out", "movers_px"), ("orbit", "movers_px"),
            ("held_out", "static_only_static_px"))
    print(f"{a.preset}, blurred set, {a.steps} steps, seeds {', '.join(map(str, a.seeds))}: each cell the seeds' "
          "figures (mean)")
    print("| variant | overrides | held-out | movers' px | orbit movers | static-only, static px |\n"
          "|---|---|---|---|---|---|")
    for v in a.variants:
        runs = [done(f"abl_{v}_s{s}") for s in a.seeds]
        figs = [json.loads((r / "subject.json").read_text()) if r else None for r in runs]  # None: not run

        def cell(x: str, y: str) -> str:
            got = [f[x][y] for f in figs if f]
            return " / ".join(f"{f[x][y]:.2f}" if f else "-" for f in figs) + (
                f" ({statistics.mean(got):.2f})" if got else "")
        cells = [cell(x, y) for x, y in cols]
        print(f"| {v} | {' '.join(overrides[v]) or 'the preset'} | " + " | ".join(cells) + " |", flush=True)


HEAD = ("| run | step | held-out PSNR | static px | movers px | dynamic-only movers | orbit PSNR | orbit movers "
        "| orbit dynamic-only movers | static-only, static px |\n|---|---|---|---|---|---|---|---|---|---|")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--preset", default="rfct-fast")
    t.add_argument("--minutes", type=float, default=0)
    t.add_argument("--steps", type=int, default=0)
    t.add_argument("--set", action="append", default=[])
    t.add_argument("--tag", default="")
    t.add_argument("--blur", action="store_true")
    t.add_argument("--scene", type=Path, help="another preparation of the synthetic capture (default: bench/scenes.py's)")
    t.add_argument("--threads", type=int, default=0)
    t.add_argument("--sheet", action="store_true")
    e = sub.add_parser("eval")
    e.add_argument("runs", nargs="+", type=Path)
    e.add_argument("--sheet", action="store_true")
    pr = sub.add_parser("probe")
    pr.add_argument("runs", nargs="+", type=Path)
    pr.add_argument("--scene", type=Path, help="the scene the runs trained on (default: bench/scenes.py's sharp one)")
    lp = sub.add_parser("lowpass")
    lp.add_argument("runs", nargs="+", type=Path)
    sh = sub.add_parser("sheet")
    sh.add_argument("run", type=Path)
    sh.add_argument("--out", type=Path, required=True)
    sh.add_argument("--time", type=float, default=0.5)
    od = sub.add_parser("order")
    od.add_argument("runs", nargs="+", type=Path)
    sm = sub.add_parser("slowmo", help="slowed time: views half-way between training frames, splatted")
    sm.add_argument("runs", nargs="+", type=Path)
    tk = sub.add_parser("tracking", help="a deformed field: does it bring each mover to one canonical place?")
    tk.add_argument("runs", nargs="+", type=Path)
    ab = sub.add_parser("ablate")
    ab.add_argument("--preset", default="rfct-fast")
    ab.add_argument("--steps", type=int, default=3000)
    ab.add_argument("--seeds", type=lambda x: [int(v) for v in x.split(",")], default=[0, 1, 2])
    ab.add_argument("--variants", type=lambda x: x.split(","), default=list(ABLATION))
    ab.add_argument("--jobs", type=int, default=2)
    ab.add_argument("--table", action="store_true", help="print the table of the runs there are; train nothing")
    a = p.parse_args()
    if a.cmd == "ablate" and set(a.variants) - set(ABLATION):
        p.error(f"unknown variants {sorted(set(a.variants) - set(ABLATION))}; choose from {', '.join(ABLATION)}")
    if a.cmd == "train":
        if not (a.minutes or a.steps):
            p.error("train needs --minutes or --steps")
        run = train(a)
        print(HEAD)
        report(run, a.sheet)
    elif a.cmd == "eval":
        print(HEAD)
        for run in a.runs:
            report(run, a.sheet)
    elif a.cmd == "lowpass":
        from nsff_core.novel_views import load_trained_model
        scenes = synthetic_scenes()
        for run in a.runs:
            r = lowpass(load_trained_model(run), scenes["capture"], scenes["sharp"])
            print(run.name, json.dumps({k: np.round(v, 2).tolist() for k, v in r.items()}), flush=True)
    elif a.cmd == "sheet":
        print(frozen_sheet(a.run, a.out, a.time))
    elif a.cmd == "ablate":
        ablate(a)
    elif a.cmd == "slowmo":
        from nsff_core.novel_views import load_trained_model
        for run in a.runs:
            r = slowmo(load_trained_model(run), synthetic_scenes()["capture"])
            print(run.name, json.dumps({k: np.round(v, 2).tolist() for k, v in r.items()}),
                  f"mean movers {np.mean(r['movers_px']):.2f}", flush=True)
    elif a.cmd == "tracking":
        from nsff_core.novel_views import load_trained_model
        for run in a.runs:
            print(run.name, [round(v, 3) for v in tracking(load_trained_model(run), synthetic_scenes()["capture"])])
    elif a.cmd == "order":
        for run in a.runs:
            print(run.name, json.dumps(depth_order(run)), flush=True)
    else:
        from nsff_core.config import Config
        from nsff_core.novel_views import load_trained_model
        scenes = synthetic_scenes()
        for run in a.runs:
            thr = Config.load(run / "config.json").loss.dy_flow_threshold
            for ckpt in sorted((run / "checkpoints").glob("step_*.pt")):
                r = probe(load_trained_model(run, checkpoint=ckpt), scenes["capture"], a.scene or scenes["sharp"], thr)
                print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
