"""Write a synthetic bullet-time capture with full ground truth.

Layout of the output folder:
    clip.mp4, clip_blur.mp4          the footage a studio would upload (sharp, and motion-blurred; not with clip=False)
    train/transforms.json, images/   the same frames with ground-truth poses, intrinsics and times
    train/gt/NNNNN.npz               depth [H,W] (view-axis), flow_fwd / flow_bwd [H,W,2] (to frame i+1 / i-1;
                                     zeros at the ends), dynamic [H,W] bool
    train_blur/                      motion-blurred frames (camera shake + object motion over the exposure),
                                     with the sharp frames' poses (not with blur_subframes=0)
    held_out/                        same times as some training frames, other camera angles; gt/NAME.npz:
                                     depth [H,W] and dynamic [H,W] bool (the movers' pixels)
    static/                          the held-out cameras with the moving objects removed
    orbit/                           the frozen-time bullet-time shot: time fixed, camera sweeping past the arc;
                                     gt/NAME.npz as held_out's
    meta.json                        the configuration and a summary
Times are normalised to [0, 1] over the clip (frame i of N: i / (N - 1)).
"""
from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from nsff_core.cameras import Intrinsics, look_at, pixel_rays
from nsff_core.files import write_json, write_npz
from nsff_core.images import write_mask, write_mp4, write_rgb
from nsff_core.progress import Progress, silent
from nsff_core.synthetic.config import SyntheticConfig
from nsff_core.synthetic.scene import (
    SceneSet, flow_between, geometry, intersect, linear_to_srgb, render, scene_set, shade,
)



def intrinsics(cfg: SyntheticConfig) -> Intrinsics:
    f = cfg.width / 2 / np.tan(np.radians(cfg.hfov_degrees) / 2)
    return Intrinsics(f, f, cfg.width / 2, cfg.height / 2, cfg.width, cfg.height)


def arc_pose(cfg: SyntheticConfig, theta_deg: float, lift: float = 0.0) -> np.ndarray:
    """Camera on the capture arc at azimuth theta (degrees), height bobbing gently; `lift` raises it."""
    th = np.radians(theta_deg)
    target = np.array(scene_set(cfg.set).target)
    y = 0.25 * np.sin(2 * th / np.radians(cfg.arc_degrees / 2)) + lift + 0.2
    eye = target + cfg.radius * np.array([np.sin(th), 0.0, np.cos(th)]) + np.array([0.0, y, 0.0])
    return look_at(eye, target + np.array([0.0, 0.1 * y, 0.0]))


def frame_theta(cfg: SyntheticConfig, i: float) -> float:
    return -cfg.arc_degrees / 2 + cfg.arc_degrees * i / (cfg.frames - 1)


def frame_time(cfg: SyntheticConfig, i: float) -> float:
    return i / (cfg.frames - 1)


def _transforms(intr: Intrinsics, frames: list[dict]) -> dict:
    return {"camera_model": "PINHOLE", **intr.to_json(), "frames": frames}


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _render_blurred(scene: SceneSet, cfg: SyntheticConfig, intr: Intrinsics, i: int, axis: np.ndarray) -> np.ndarray:
    """Average sub-exposures in linear light: the camera moves along the arc and shakes about `axis` [3],
    objects move."""
    acc = np.zeros((intr.height, intr.width, 3), dtype=np.float32)
    for s in np.linspace(-0.5, 0.5, cfg.blur_subframes):
        u = i + s * cfg.exposure
        c2w = arc_pose(cfg, frame_theta(cfg, u))
        c2w[:3, :3] = c2w[:3, :3] @ _rotation(axis, s * cfg.shake_degrees)
        # One ray per pixel per sub-exposure: averaging the sub-exposures anti-aliases already.
        o, d = pixel_rays(c2w, intr)
        t = float(np.clip(frame_time(cfg, u), 0, 1))
        hits = intersect(scene, o.reshape(-1, 3), d.reshape(-1, 3), t)
        acc += shade(scene, hits, t).reshape(intr.height, intr.width, 3)
    return linear_to_srgb(acc / cfg.blur_subframes)


def _view_truth(scene: SceneSet, c2w: np.ndarray, intr: Intrinsics, time: float) -> tuple:
    """A view's hits at pixel centres and its ground truth {depth [H, W] (view axis), dynamic [H, W] (the
    movers' pixels)}."""
    hits, depth = geometry(scene, c2w, intr, time)
    return hits, {"depth": depth, "dynamic": scene.is_dynamic(hits.obj).reshape(intr.height, intr.width)}


def _train_frame(scene: SceneSet, cfg: SyntheticConfig, intr: Intrinsics, poses: list, times: list, i: int,
                 shake_axis: np.ndarray) -> dict:
    """Training frame i: the sharp image [H, W, 3], its ground truth and (with sub-frames) the blurred one."""
    N = len(poses)
    hits, truth = _view_truth(scene, poses[i], intr, times[i])
    zero = np.zeros((intr.height, intr.width, 2), np.float32)
    return {
        "image": render(scene, poses[i], intr, times[i]), **truth,
        "flow_fwd": flow_between(scene, hits, times[i], poses[i + 1], times[i + 1], intr) if i + 1 < N else zero,
        "flow_bwd": flow_between(scene, hits, times[i], poses[i - 1], times[i - 1], intr) if i > 0 else zero,
        "blur": _render_blurred(scene, cfg, intr, i, shake_axis) if cfg.blur_subframes else None,
    }


def _view(scene: SceneSet, intr: Intrinsics, c2w: np.ndarray, time: float, truth: bool) -> dict:
    """An evaluation view: the image [H, W, 3] and, with `truth`, its depth and movers' mask."""
    return {"image": render(scene, c2w, intr, time), **(_view_truth(scene, c2w, intr, time)[1] if truth else {})}


def _map(fn, jobs: list[tuple], workers: int, done=lambda k: None) -> list:
    """[fn(*job) for job in jobs], calling done(k) as the k-th comes back; in `workers` processes when more
    than one (the renders are numpy code that holds the GIL; spawned, not forked, so a parent's threads,
    torch's, cannot deadlock them)."""
    def collect(results) -> list:
        out = []
        for k, r in enumerate(results):
            out.append(r)
            done(k)
        return out

    if workers <= 1 or len(jobs) <= 1:
        return collect(fn(*j) for j in jobs)
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
        return collect(pool.map(fn, *zip(*jobs)))


def generate(out: str | Path, cfg: SyntheticConfig = SyntheticConfig(), progress: Progress = silent,
             workers: int | None = None) -> dict:
    """Render the whole capture into `out` (created; must not hold a previous capture). Returns meta.
    `workers`: processes rendering views side by side (default: one a CPU core); the output is the same."""
    out = Path(out)
    if (out / "meta.json").exists():
        raise FileExistsError(f"{out} already holds a synthetic capture; choose another folder")
    say = progress
    workers = (os.cpu_count() or 1) if workers is None else workers
    scene = scene_set(cfg.set, cfg.texture_detail)
    intr = intrinsics(cfg)
    rng = np.random.default_rng(cfg.seed)
    N = cfg.frames
    poses = [arc_pose(cfg, frame_theta(cfg, i)) for i in range(N)]
    times = [frame_time(cfg, i) for i in range(N)]
    shake = [rng.normal(size=3) for _ in range(N)]  # each blurred frame's shake axis, drawn in frame order

    say("synthetic", 0.0, f"{N} frames")
    rendered = _map(_train_frame, [(scene, cfg, intr, poses, times, i, shake[i]) for i in range(N)], workers,
                    lambda k: say("synthetic", 0.9 * (k + 1) / N, f"frame {k + 1}/{N}"))
    sharp, blurred, frames = [], [], []
    for i, r in enumerate(rendered):
        name = f"{i:05d}"
        write_rgb(out / "train" / "images" / f"{name}.png", r["image"])
        write_npz(out / "train" / "gt" / f"{name}.npz", depth=r["depth"], flow_fwd=r["flow_fwd"],
                  flow_bwd=r["flow_bwd"], dynamic=r["dynamic"])
        write_mask(out / "train" / "gt" / f"{name}_dynamic.png", r["dynamic"])
        if r["blur"] is not None:
            write_rgb(out / "train_blur" / "images" / f"{name}.png", r["blur"])
            blurred.append(r["blur"])
        sharp.append(r["image"])
        frames.append({
            "file_path": f"images/{name}.png", "transform_matrix": poses[i].tolist(), "time": times[i],
            "frame_index": i, "timestamp": i / cfg.fps,
        })
    write_json(out / "train" / "transforms.json", _transforms(intr, frames))
    if cfg.clip:
        write_mp4(out / "clip.mp4", sharp, cfg.fps)
    if cfg.blur_subframes:
        write_json(out / "train_blur" / "transforms.json", _transforms(intr, frames))
        if cfg.clip:
            write_mp4(out / "clip_blur.mp4", blurred, cfg.fps)

    say("synthetic", 0.9, "held-out views, static set, frozen-time orbit")
    step = cfg.arc_degrees / (N - 1)
    held = []
    for k in range(cfg.held_out_every // 2, N, cfg.held_out_every) if cfg.held_out_every else ():
        for j, (dth, lift) in enumerate(((0.5 * step, 0.35), (-0.5 * step, -0.35))):
            held.append({"file_path": f"images/{k:05d}_{j}.png",
                         "transform_matrix": arc_pose(cfg, frame_theta(cfg, k) + dth, lift).tolist(),
                         "time": times[k], "frame_index": k})
    mid = N // 2
    half = cfg.arc_degrees / 2 + cfg.orbit_extra_degrees
    orbit = [{"file_path": f"images/{j:05d}.png", "transform_matrix": arc_pose(cfg, th).tolist(), "time": times[mid],
              "frame_index": mid} for j, th in enumerate(np.linspace(-half, half, cfg.orbit_frames))]
    # the held-out cameras again with the movers taken out: the reference for static-only renders (Fig. 6)
    empty = replace(scene, spheres=tuple(s for s in scene.spheres if not s.dynamic))
    sets = [(name, sc, views, truth) for name, sc, views, truth in
            (("held_out", scene, held, True), ("static", empty, held, False), ("orbit", scene, orbit, True)) if views]
    jobs = [(sc, intr, np.asarray(v["transform_matrix"]), v["time"], truth) for _, sc, views, truth in sets
            for v in views]
    views = iter(_map(_view, jobs, workers))
    for folder, _, vs, truth in sets:
        for v in vs:
            r = next(views)
            name = Path(v["file_path"]).stem
            write_rgb(out / folder / v["file_path"], r["image"])
            if truth:
                write_npz(out / folder / "gt" / f"{name}.npz", depth=r["depth"], dynamic=r["dynamic"])
        write_json(out / folder / "transforms.json", _transforms(intr, vs))

    meta = {"config": asdict(cfg), "frames": N, "held_out_views": len(held), "orbit_frames": len(orbit),
            "frozen_time": times[mid], "dynamic_fraction": float(np.mean([np.load(out / "train" / "gt" / f"{i:05d}.npz")["dynamic"].mean() for i in range(N)]))}
    write_json(out / "meta.json", meta)
    say("synthetic", 1.0, "done")
    return meta
