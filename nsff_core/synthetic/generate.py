"""Write a synthetic bullet-time capture with full ground truth.

Layout of the output folder:
    clip.mp4, clip_blur.mp4          the footage a studio would upload (sharp, and motion-blurred)
    train/transforms.json, images/   the same frames with ground-truth poses, intrinsics and times
    train/gt/NNNNN.npz               depth [H,W] (view-axis), flow_fwd / flow_bwd [H,W,2] (to frame i+1 / i-1;
                                     zeros at the ends), dynamic [H,W] bool
    train_blur/                      motion-blurred frames (camera shake + object motion over the exposure),
                                     with the sharp frames' poses
    held_out/                        same times as some training frames, other camera angles; gt/NAME.npz:
                                     depth [H,W] and dynamic [H,W] bool (the movers' pixels)
    static/                          the held-out cameras with the moving objects removed
    orbit/                           the frozen-time bullet-time shot: time fixed, camera sweeping past the arc;
                                     gt/NAME.npz as held_out's
    meta.json                        the configuration and a summary
Times are normalised to [0, 1] over the clip (frame i of N: i / (N - 1)).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from nsff_core.cameras import Intrinsics, look_at, pixel_rays
from nsff_core.files import write_json, write_npz
from nsff_core.images import write_mask, write_mp4, write_rgb
from nsff_core.progress import Progress, silent
from nsff_core.synthetic.scene import (
    SceneSet, default_set, flow_between, geometry, intersect, linear_to_srgb, render, shade,
)


@dataclass(frozen=True)
class SyntheticConfig:
    width: int = 256
    height: int = 144
    frames: int = 36
    fps: float = 12.0
    hfov_degrees: float = 55.0
    radius: float = 5.0  # camera distance from the look-at point (0, 0, -5)
    arc_degrees: float = 40.0  # total horizontal sweep of the capture
    orbit_extra_degrees: float = 10.0  # the frozen-time orbit sweeps this much past each end
    orbit_frames: int = 24
    held_out_every: int = 6
    blur_subframes: int = 7
    exposure: float = 0.8  # fraction of the frame interval the shutter is open
    shake_degrees: float = 0.6  # camera rotation over one exposure in the blurred variant
    texture_detail: float = 1.0  # texture frequency scale (below 1: smoother, for quick tests)
    seed: int = 0


TARGET = np.array([0.0, 0.0, -5.0])


def intrinsics(cfg: SyntheticConfig) -> Intrinsics:
    f = cfg.width / 2 / np.tan(np.radians(cfg.hfov_degrees) / 2)
    return Intrinsics(f, f, cfg.width / 2, cfg.height / 2, cfg.width, cfg.height)


def arc_pose(cfg: SyntheticConfig, theta_deg: float, lift: float = 0.0) -> np.ndarray:
    """Camera on the capture arc at azimuth theta (degrees), height bobbing gently; `lift` raises it."""
    th = np.radians(theta_deg)
    y = 0.25 * np.sin(2 * th / np.radians(cfg.arc_degrees / 2)) + lift + 0.2
    eye = TARGET + cfg.radius * np.array([np.sin(th), 0.0, np.cos(th)]) + np.array([0.0, y, 0.0])
    return look_at(eye, TARGET + np.array([0.0, 0.1 * y, 0.0]))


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


def _render_blurred(scene: SceneSet, cfg: SyntheticConfig, intr: Intrinsics, i: int, rng) -> np.ndarray:
    """Average sub-exposures in linear light: the camera moves along the arc and shakes, objects move."""
    axis = rng.normal(size=3)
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


def _view_truth(scene: SceneSet, c2w: np.ndarray, intr: Intrinsics, time: float) -> dict:
    """An evaluation view's ground truth: depth [H, W] (view axis) and dynamic [H, W] (the movers' pixels)."""
    hits, depth = geometry(scene, c2w, intr, time)
    return {"depth": depth, "dynamic": scene.is_dynamic(hits.obj).reshape(intr.height, intr.width)}


def generate(out: str | Path, cfg: SyntheticConfig = SyntheticConfig(), progress: Progress = silent) -> dict:
    """Render the whole capture into `out` (created; must not hold a previous capture). Returns meta."""
    out = Path(out)
    if (out / "meta.json").exists():
        raise FileExistsError(f"{out} already holds a synthetic capture; choose another folder")
    say = progress
    scene = default_set(cfg.texture_detail)
    intr = intrinsics(cfg)
    rng = np.random.default_rng(cfg.seed)
    N = cfg.frames
    poses = [arc_pose(cfg, frame_theta(cfg, i)) for i in range(N)]
    times = [frame_time(cfg, i) for i in range(N)]

    sharp, blurred, frames = [], [], []
    for i in range(N):
        say("synthetic", i / N, f"frame {i + 1}/{N}")
        img = render(scene, poses[i], intr, times[i])
        hits, depth = geometry(scene, poses[i], intr, times[i])
        zero = np.zeros((intr.height, intr.width, 2), np.float32)
        fwd = flow_between(scene, hits, times[i], poses[i + 1], times[i + 1], intr) if i + 1 < N else zero
        bwd = flow_between(scene, hits, times[i], poses[i - 1], times[i - 1], intr) if i > 0 else zero
        dyn = scene.is_dynamic(hits.obj).reshape(intr.height, intr.width)
        name = f"{i:05d}"
        write_rgb(out / "train" / "images" / f"{name}.png", img)
        write_npz(out / "train" / "gt" / f"{name}.npz", depth=depth, flow_fwd=fwd, flow_bwd=bwd, dynamic=dyn)
        write_mask(out / "train" / "gt" / f"{name}_dynamic.png", dyn)
        blur = _render_blurred(scene, cfg, intr, i, rng)
        write_rgb(out / "train_blur" / "images" / f"{name}.png", blur)
        sharp.append(img)
        blurred.append(blur)
        frames.append({
            "file_path": f"images/{name}.png", "transform_matrix": poses[i].tolist(), "time": times[i],
            "frame_index": i, "timestamp": i / cfg.fps,
        })
    write_json(out / "train" / "transforms.json", _transforms(intr, frames))
    write_json(out / "train_blur" / "transforms.json", _transforms(intr, frames))
    write_mp4(out / "clip.mp4", sharp, cfg.fps)
    write_mp4(out / "clip_blur.mp4", blurred, cfg.fps)

    say("synthetic", 0.9, "held-out views")
    step = cfg.arc_degrees / (N - 1)
    held = []
    for k in range(cfg.held_out_every // 2, N, cfg.held_out_every):
        for j, (dth, lift) in enumerate(((0.5 * step, 0.35), (-0.5 * step, -0.35))):
            c2w = arc_pose(cfg, frame_theta(cfg, k) + dth, lift)
            name = f"{k:05d}_{j}"
            write_rgb(out / "held_out" / "images" / f"{name}.png", render(scene, c2w, intr, times[k]))
            write_npz(out / "held_out" / "gt" / f"{name}.npz", **_view_truth(scene, c2w, intr, times[k]))
            held.append({"file_path": f"images/{name}.png", "transform_matrix": c2w.tolist(), "time": times[k],
                         "frame_index": k})
    write_json(out / "held_out" / "transforms.json", _transforms(intr, held))

    say("synthetic", 0.93, "static set")
    # the held-out cameras again with the movers taken out: the reference for static-only renders (Fig. 6)
    empty = replace(scene, spheres=tuple(s for s in scene.spheres if not s.dynamic))
    for v in held:
        write_rgb(out / "static" / v["file_path"], render(empty, np.asarray(v["transform_matrix"]), intr, v["time"]))
    write_json(out / "static" / "transforms.json", _transforms(intr, held))

    say("synthetic", 0.95, "frozen-time orbit")
    mid = N // 2
    half = cfg.arc_degrees / 2 + cfg.orbit_extra_degrees
    orbit = []
    for j, th in enumerate(np.linspace(-half, half, cfg.orbit_frames)):
        c2w = arc_pose(cfg, th)
        name = f"{j:05d}"
        write_rgb(out / "orbit" / "images" / f"{name}.png", render(scene, c2w, intr, times[mid]))
        write_npz(out / "orbit" / "gt" / f"{name}.npz", **_view_truth(scene, c2w, intr, times[mid]))
        orbit.append({"file_path": f"images/{name}.png", "transform_matrix": c2w.tolist(), "time": times[mid],
                      "frame_index": mid})
    write_json(out / "orbit" / "transforms.json", _transforms(intr, orbit))

    meta = {"config": asdict(cfg), "frames": N, "held_out_views": len(held), "orbit_frames": len(orbit),
            "frozen_time": times[mid], "dynamic_fraction": float(np.mean([np.load(out / "train" / "gt" / f"{i:05d}.npz")["dynamic"].mean() for i in range(N)]))}
    write_json(out / "meta.json", meta)
    say("synthetic", 1.0, "done")
    return meta
