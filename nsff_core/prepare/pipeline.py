"""`prepare`: from a clip (or frames, or a posed capture) to a scene the NSFF-RFCT core trains on.

Scene folder written:
    transforms.json        nerfstudio convention (OpenGL camera-to-world), per-frame time, frame_index,
                           timestamp, near/far and paths of the per-frame priors; scene bounds and the
                           normalisation for NDC
    images/NNNNN.png       undistorted frames at the working size
    images_full/NNNNN.png  the same frames at the clip's own size, where it is larger (`full_file_path`, and the
                           top-level `full_size`): what textured renders above the working size draw from
    flow/NNNNN.npz         flow_fwd (to the next frame), flow_bwd (to the previous), float16 [H, W, 2], with
                           fwd_valid / bwd_valid consistency masks (False where there is no neighbour)
    masks/NNNNN.png        motion masks (255 = moving)
    subject/NNNNN.png      the subject's silhouettes (255 = subject; `subject_mask_path`), where one was found: the
                           studio's box or what the cameras aim at, carried along the clip (`subject.segment`;
                           report.json `subject` says how), and sheet.jpg: six frames with it tinted
    depth/NNNNN.npy        depth prior, float32 [H, W], view-axis depth in world units; NaN where there is none
                           (the classical prior, made from static points, has none inside the motion masks)
    sparse/points3D.ply    the static 3D points (COLMAP's, or triangulated with known poses)
    colmap/                the SfM workspace (database, masked input frames at `sfm_size`, model at that size)
                           when poses were estimated
    report.json            what was done, timings, quality figures; on failure the error, and what exists
Everything computed before a failure stays on disk.
"""
from __future__ import annotations

import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from nsff_core.cameras import Intrinsics, project
from nsff_core.files import write_json, write_npz, write_ply
from nsff_core.images import write_mask, write_rgb
from nsff_core.prepare import depth as depth_prior
from nsff_core.prepare import depth_models
from nsff_core.prepare.bounds import depth_bounds, normalization
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.flow import FlowEstimator, FlowPair, make_estimator
from nsff_core.prepare.frames import VIDEO_EXTENSIONS, Frame, read_image_folder, read_video, resize
from nsff_core.prepare.known_poses import PosedCapture, read_llff, read_transforms
from nsff_core.prepare.masks import (
    agreed_motion, clean_mask, depth_from_flow, fundamental_from_flow, fundamental_from_poses, motion_evidence,
    rigid_flow,
)
from nsff_core.prepare.options import (
    DEPTH_AUTO, DEPTH_NONE, FRAMES_STAGE, SUBJECT_SHEET, SUBJECT_STAGE, PrepareOptions,
)
from nsff_core.prepare.register import Registration, register_by_flow
from nsff_core.prepare.sfm import run_sfm, sfm_size, undistort_maps, undistort_points
from nsff_core.progress import Progress, silent, sub
from nsff_core.subject.segment import segment
from nsff_core.subject.segment import sheet as segment_sheet


@dataclass
class Capture:
    """What every path hands to the common stages: frames at working size with their cameras."""

    frames: list[Frame]
    c2w: list[np.ndarray]  # OpenGL [4, 4]
    intrinsics: list[Intrinsics]
    times: list[float]
    points: np.ndarray  # [P, 3] static world points
    colors: np.ndarray  # [P, 3] uint8
    sparse: list[tuple[np.ndarray, np.ndarray]]  # per frame: (uv [n, 2], depth [n]) of points it sees
    bounds: np.ndarray | None = None  # [N, 2] given by the input


class _Run:
    """Stage bookkeeping: timings into the report, report.json rewritten after every stage."""

    def __init__(self, out: Path, progress: Progress):
        self.out, self.progress = out, progress
        self.report: dict = {"status": "running", "timings_s": {}, "warnings": []}

    def save(self):
        write_json(self.out / "report.json", self.report)

    @contextmanager
    def stage(self, name: str):
        t = time.perf_counter()
        yield
        self.report["timings_s"][name] = round(time.perf_counter() - t, 3)
        self.save()


def prepare(inp: str | Path, out: str | Path, options: PrepareOptions = PrepareOptions(),
            progress: Progress = silent) -> dict:
    """Run every stage; returns the report. Raises PrepareError (the report then records it)."""
    inp, out = Path(inp), Path(out)
    _claim_output(out, options.force)
    run = _Run(out, progress)
    run.report["input"] = str(inp)
    run.report["options"] = asdict(options)
    t0 = time.perf_counter()
    try:
        scene = _prepare(inp, out, options, run)
    except PrepareError as e:
        run.report.update(status="failed", error=e.to_json(),
                          kept=sorted(p.name for p in out.iterdir() if p.name != "report.json"))
        run.save()
        raise
    run.report["status"] = "done"
    run.report["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
    run.report["scene"] = scene
    run.save()
    progress("done", 1.0, f"scene ready in {out}")
    return run.report


def _claim_output(out: Path, force: bool) -> None:
    if out.exists() and any(out.iterdir()):
        if not force:
            raise PrepareError("setup", "output_exists", f"{out} exists and is not empty",
                               "choose a new --out folder, or pass --force to replace it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def _input_kind(inp: Path) -> str:
    if not inp.exists():
        raise PrepareError(FRAMES_STAGE, "input_missing", f"{inp} does not exist", "check the input path")
    if inp.is_dir():
        if (inp / "transforms.json").is_file():
            return "transforms"
        if (inp / "poses_bounds.npy").is_file():
            return "llff"
        return "images"
    if inp.suffix.lower() in VIDEO_EXTENSIONS:
        return "video"
    raise PrepareError(FRAMES_STAGE, "not_a_video", f"{inp.name} is not a video "
                       f"({', '.join(sorted(VIDEO_EXTENSIONS))}) nor a folder", "give a video file, a folder of "
                       "frames, or a folder with transforms.json or poses_bounds.npy")


# what one pixel of one frame costs the scene on disk, at most: the PNG (3), two float16 flows (8) and
# validity masks (2), a float32 depth (4), the motion mask (1), with room for COLMAP's database and the copy
# of the frames it undistorts
BYTES_PER_FRAME_PIXEL = 32


def _check_disk(out: Path, frames: int, width: int, height: int, full: list[int] | None = None) -> None:
    """Refuse before writing anything when the scene cannot fit on the disk under `out` (with the frames at the
    source size `full` too, where they are kept: a PNG of at most 3 bytes a pixel each, and COLMAP's copy, which
    reads them at up to that size, with its mask, 4 more)."""
    need = frames * (width * height * BYTES_PER_FRAME_PIXEL + (7 * full[0] * full[1] if full else 0))
    where = next(p for p in (out, *out.parents) if p.exists())
    free = shutil.disk_usage(where).free
    if free < need:
        raise PrepareError(FRAMES_STAGE, "disk_full", f"the scene's {frames} frames at {width}x{height} need up to "
                           f"{need / 1024**2:.0f} MiB and the disk holding {where} has {free / 1024**2:.0f} MiB "
                           "free", "free disk space, or prepare fewer frames (--max-frames) or smaller ones (--height)")


def _prepare(inp: Path, out: Path, opt: PrepareOptions, run: _Run) -> dict:
    if opt.subject_box is not None:
        opt.subject_box.validate()
    kind = _input_kind(inp)
    say = run.progress
    flow_est = make_estimator(opt.flow_weights)
    with run.stage(FRAMES_STAGE):
        say(FRAMES_STAGE, 0.0, "reading frames")
        if kind == "video":
            frames, info = read_video(inp, opt.selection)
            posed = None
        elif kind == "images":
            frames, info = read_image_folder(inp, opt.selection)
            posed = None
        else:
            posed = read_transforms(inp, opt.selection) if kind == "transforms" else read_llff(inp, opt.selection)
            frames, info = posed.frames, posed.info
        run.report["source"] = info
        larger = info["source_size"][0] * info["source_size"][1] > info["working_size"][0] * info["working_size"][1]
        if larger and not info.get("full_size_kept"):
            run.report["warnings"].append(
                f"the frames at the clip's own size ({info['source_size'][0]}x{info['source_size'][1]}) were not "
                "kept: together they exceed the memory budget; renders above the working size are textured from "
                "the working-size frames (prepare fewer frames with --max-frames to keep them)")
        if len(frames) < opt.min_frames:
            raise PrepareError(FRAMES_STAGE, "too_few_frames", f"only {len(frames)} frames were read "
                               f"(at least {opt.min_frames} are needed)",
                               "give a longer clip, a wider --start/--end, a higher --fps or a larger --max-frames")
        _check_disk(out, len(frames), *info["working_size"],
                    full=info["source_size"] if info.get("full_size_kept") else None)
        run.report["frames"] = {"read": len(frames), "source_indices": [f.source_index for f in frames],
                                "in_range": info.get("in_range", len(frames)), "stride": info.get("stride", 1)}
        every = f" (every {_ordinal(info['stride'])})" if info.get("stride", 1) > 1 else ""
        say(FRAMES_STAGE, 0.05, f"{len(frames)} of {run.report['frames']['in_range']} frames{every} at "
            f"{info['working_size'][0]}x{info['working_size'][1]}")

    if posed is None:
        cap = _estimate_poses(frames, out, opt, flow_est, run)
    else:
        cap = _known_poses(posed, out, flow_est, run)
    return _common_stages(cap, out, opt, flow_est, run, kind)


def _subject_masks(cap: Capture, images: list[np.ndarray], pairs: list[FlowPair], motion: list[np.ndarray],
                   opt: PrepareOptions, run: _Run) -> np.ndarray | None:
    """The subject's silhouettes [N, H, W] bool (`subject.segment`), or None where no subject is found; what found
    them goes into the report."""
    n = len(images)
    box = None
    if opt.subject_box is not None:
        stamps = np.array([f.timestamp for f in cap.frames])
        k = int(np.argmin(np.abs(stamps - opt.subject_box.time)))
        step = float(np.median(np.diff(stamps))) if n > 1 else 0.0
        if abs(stamps[k] - opt.subject_box.time) > max(step, 1e-6):
            raise PrepareError(SUBJECT_STAGE, "bad_option",
                               f"the subject box is at {opt.subject_box.time:g} s, outside the frames kept "
                               f"({stamps[0]:.2f}-{stamps[-1]:.2f} s)",
                               "give a time inside the part of the clip being prepared")
        h, w = images[k].shape[:2]
        box = (k, opt.subject_box.pixels(w, h))
    to_previous = [pairs[k - 1].bwd if k > 0 else None for k in range(n)]
    to_next = [pairs[k].fwd if k < n - 1 else None for k in range(n)]
    masks, found = segment(images, np.stack(cap.c2w), cap.intrinsics, motion, to_previous, to_next, box,
                           opt.mask_dilate_px)
    run.report[SUBJECT_STAGE] = found
    run.progress(SUBJECT_STAGE, 0.92, "the subject: " + (f"found from the {found['seed']}" if masks is not None
                                                         else found["why_none"]))
    return masks


def _ordinal(k: int) -> str:
    return f"{k}{'th' if 10 <= k % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(k % 10, 'th')}"


def _pairs(images: list[np.ndarray], intrinsics: list[Intrinsics], est: FlowEstimator, report) -> list[FlowPair]:
    """Flow between each consecutive pair (i, i + 1), each pair compared in one camera (`FlowEstimator.pair`)."""
    out = []
    K = [intr.matrix() for intr in intrinsics]
    for i in range(len(images) - 1):
        out.append(est.pair(images[i], images[i + 1], K[i], K[i + 1]))
        report((i + 1) / (len(images) - 1), f"flow {i + 1}/{len(images) - 1}")
    return out


def _neighbour_flows(pairs: list[FlowPair], k: int):
    """(neighbour index, flow from k to it [H, W, 2], validity [H, W]) for frame k's next and previous frames."""
    if k < len(pairs):
        yield k + 1, pairs[k].fwd, pairs[k].fwd_valid
    if k > 0:
        yield k - 1, pairs[k - 1].bwd, pairs[k - 1].bwd_valid


def _frame_motion(k: int, cap: Capture, pairs: list[FlowPair], depth: np.ndarray, opt: PrepareOptions) -> np.ndarray:
    """Raw motion evidence [H, W] of frame k from its posed neighbours (`masks` module docstring): the flow to
    each neighbour tested against its epipolar line, the depth prior's rigid flow and the rigid flow of the
    depth the other neighbour's flow triangulates; moving where every consistent neighbour agrees."""
    flows = list(_neighbour_flows(pairs, k))
    K = lambda i: cap.intrinsics[i].matrix()  # noqa: E731
    evidence = []
    for j, flow, valid in flows:
        predicted = [rigid_flow(depth, cap.c2w[k], cap.c2w[j], K(k), K(j))]
        for o, flow_o, valid_o in flows:
            if o != j:
                z = depth_from_flow(flow_o, cap.c2w[k], cap.c2w[o], K(k), K(o))
                z = np.where(valid_o & (z > 0) & np.isfinite(z), z, np.nan)
                predicted.append(rigid_flow(z, cap.c2w[k], cap.c2w[j], K(k), K(j)))
        F = fundamental_from_poses(cap.c2w[k], cap.c2w[j], K(k), K(j))
        evidence.append((motion_evidence(flow, valid, F, predicted, opt.epipolar_px, opt.residual_px,
                                         opt.residual_rel), valid))
    return agreed_motion(evidence)


def _check_camera_moves(images: list[np.ndarray], est: FlowEstimator, min_px: float) -> float:
    """The largest lower-quartile flow magnitude between far-apart frames; the camera is static below min_px."""
    n = len(images)
    moved = max(float(np.percentile(np.linalg.norm(est(images[a], images[b]), axis=-1), 25))
                for a, b in ((0, n // 2), (0, n - 1), (n // 2, n - 1)))
    if moved < min_px:
        raise PrepareError("poses", "camera_static", f"the camera does not move (background shifts {moved:.2f} px "
                           "across the clip)", "bullet time needs a camera moving around the subject: film while "
                           "walking an arc, or give known poses")
    return moved


def _estimate_poses(frames: list[Frame], out: Path, opt: PrepareOptions, est: FlowEstimator, run: _Run) -> Capture:
    say = run.progress
    images = [f.image for f in frames]
    names = [f"{k:05d}.png" for k in range(len(frames))]
    work = out / "colmap"
    working = (images[0].shape[1], images[0].shape[0])
    full = frames[0].full
    size = sfm_size((full.shape[1], full.shape[0]), working) if full is not None else working
    # the frames COLMAP reads, and their motion masks made at that size: masks made on small working frames and
    # scaled up cover far more (a 160x90 clip prepared 48 px high, eight runs each: with its masks made at 86x48,
    # a focal 0.18-1.27 of the truth, rotations 0.18-8.5 deg off and one run failed; made at 160x90, 0.97-0.98 and
    # 0.13-0.23 deg)
    seen = images if size == working else [resize(f.full, size) for f in frames]
    with run.stage("initial_masks"):
        run.report["camera_motion_px"] = _check_camera_moves(images, est, opt.min_camera_motion_px)
        report = sub(say, "initial_masks", 0.05, 0.15)
        pairs: dict[tuple[int, int], FlowPair] = {}  # (a, b), a < b: each pair's flow computed once
        for k, img in enumerate(seen):
            write_rgb(work / "images" / names[k], img)
            evidence = np.zeros(img.shape[:2], bool)
            # Neighbours 1 and 3 frames away: wider baselines expose motion the nearest pair hides.
            for j in (k - 3, k - 1, k + 1, k + 3):
                if 0 <= j < len(seen):
                    a, b = min(k, j), max(k, j)
                    if (a, b) not in pairs:
                        pairs[a, b] = est.pair(seen[a], seen[b])
                    p = pairs[a, b]
                    flow, valid = (p.fwd, p.fwd_valid) if j > k else (p.bwd, p.bwd_valid)
                    F = fundamental_from_flow(flow, valid)
                    evidence |= motion_evidence(flow, valid, F, [], opt.epipolar_px, 0, 0)
            for a, b in [ab for ab in pairs if ab[0] <= k - 3]:
                del pairs[a, b]  # no later frame needs it
            moving = clean_mask(evidence, 2 * opt.mask_dilate_px)
            # COLMAP reads <image name>.png and skips features where the mask is black.
            write_mask(work / "masks" / f"{names[k]}.png", ~moving)
            report((k + 1) / len(images), f"initial motion mask {k + 1}/{len(images)}")
    del seen

    with run.stage("poses"):
        sequential = opt.matching == "sequential" or (opt.matching == "auto" and len(frames) > opt.exhaustive_max)
        sfm = run_sfm(work / "images", work / "masks", work, names, sequential, opt.camera_model,
                      sub(say, "poses", 0.15, 0.5)).scaled(*working)
        # COLMAP's camera without its distortion from here on: the frames as pinhole images
        maps = undistort_maps(sfm.intrinsics, sfm.k1) if sfm.k1 != 0 else None
        pinhole = [img if maps is None else cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR,
                                                      borderMode=cv2.BORDER_REFLECT) for img in images]
        full_maps = None  # the same undistortion at the source size, for the frames kept at it
        if maps is not None and frames[0].full is not None:
            fh, fw = frames[0].full.shape[:2]
            full_maps = undistort_maps(sfm.intrinsics.scaled(fw, fh), sfm.k1)
        by_name = {n: k for k, n in enumerate(names)}
        reg = Registration({by_name[n]: c2w for n, c2w in sfm.c2w.items()}, sfm.points, sfm.colors,
                           {by_name[n]: (undistort_points(uv, sfm.intrinsics, sfm.k1), idx)
                            for n, (uv, idx) in sfm.observations.items()})
        mapped = sorted(reg.c2w)
        if len(mapped) < len(names):
            register_by_flow(pinhole, reg, sfm.intrinsics.matrix(), est, sub(say, "poses", 0.5, 0.55))
        failed = [n for k, n in enumerate(names) if k not in reg.c2w]
        frac = 1 - len(failed) / len(names)
        placed = {k: v for k, v in reg.by_flow.items() if v["placed"]}
        run.report["poses"] = {
            "source": "colmap", "camera_model": opt.camera_model, "matching": "sequential" if sequential else
            "exhaustive", "registered": len(names) - len(failed), "total": len(names),
            "registered_fraction": round(frac, 4), "failed_frames": failed,
            "failed_source_indices": [frames[names.index(n)].source_index for n in failed],
            "registered_by_colmap": len(mapped), "registered_by_flow": [names[k] for k in sorted(placed)],
            "mean_reprojection_error_px": round(sfm.mean_reprojection_error, 4),
            "flow_registration_error_px": round(float(np.mean([v["error_px"] for v in placed.values()])), 4)
            if placed else None, "models": sfm.num_models, "mapping_attempts": sfm.mapping_attempts,
            "points": len(sfm.points), "k1": sfm.k1, "intrinsics": sfm.intrinsics.as_dict(), "sfm_size": list(size),
        }
        if frac < opt.min_registered:
            raise PrepareError("poses", "sfm_too_few_registered", f"only {len(names) - len(failed)} of {len(names)} "
                               f"frames could be placed, {len(mapped)} by COLMAP (failed: {', '.join(failed[:12])}"
                               f"{' ...' if len(failed) > 12 else ''})",
                               "film more slowly with more overlap and a textured static background, use more "
                               "frames (--fps), or give known poses")
        if placed:
            run.report["warnings"].append(f"COLMAP placed {len(mapped)} of {len(names)} frames; {len(placed)} more "
                                          "were placed by tracking its points with optical flow")
        if failed:
            run.report["warnings"].append(f"{len(failed)} frames failed to register and were dropped: "
                                          f"{', '.join(failed)}")

    with run.stage("undistort"):
        keep = sorted(reg.c2w)
        kept_frames, sparse = [], []
        for k in keep:
            full = frames[k].full
            if full is not None and full_maps is not None:
                full = cv2.remap(full, full_maps[0], full_maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            kept_frames.append(replace(frames[k], image=pinhole[k], full=full))
            uv, idx = reg.observations[k]
            _, z = project(reg.points[idx].reshape(-1, 3), reg.c2w[k], sfm.intrinsics.matrix())
            sparse.append((uv, z))
    t = _times(kept_frames)
    return Capture(kept_frames, [reg.c2w[k] for k in keep], [sfm.intrinsics] * len(keep), t, reg.points,
                   reg.colors, sparse)


def _times(frames: list[Frame]) -> list[float]:
    """Normalised times in [0, 1] from the frames' timestamps."""
    ts = np.array([f.timestamp for f in frames], dtype=np.float64)
    span = ts[-1] - ts[0]
    return ((ts - ts[0]) / span).tolist() if span > 0 else np.linspace(0, 1, len(ts)).tolist()


def _known_poses(posed: PosedCapture, out: Path, est: FlowEstimator, run: _Run) -> Capture:
    say = run.progress
    with run.stage("poses"):
        c2w = np.stack(posed.c2w)
        extent = float(np.ptp(c2w[:, :3, 3], axis=0).max())
        if extent < 1e-6:
            raise PrepareError("poses", "camera_static", "all given cameras sit at the same position",
                               "bullet time needs cameras at different positions around the subject")
        frames = []
        for f, intr, dist in zip(posed.frames, posed.intrinsics, posed.distortion):
            img, full = f.image, f.full
            if dist is not None:
                K = intr.matrix()
                img = cv2.undistort(img, K, dist, None, K)
                if full is not None:
                    K = intr.scaled(full.shape[1], full.shape[0]).matrix()
                    full = cv2.undistort(full, K, dist, None, K)
            frames.append(replace(f, image=img, full=full))
        run.report["poses"] = {"source": posed.info["kind"], "registered": len(frames), "total": len(frames),
                               "registered_fraction": 1.0, "failed_frames": [],
                               "undistorted": any(d is not None for d in posed.distortion)}
    with run.stage("triangulate"):
        # Static points from flow matches with a partner a few frames away (a wider baseline than i+1).
        report = sub(say, "triangulate", 0.1, 0.5)
        pts, cols, sparse = [], [], []
        n = len(frames)
        for i in range(n):
            j = i + 3 if i + 3 < n else max(i - 3, 0)  # n >= min_frames > 3
            Ki, Kj = posed.intrinsics[i].matrix(), posed.intrinsics[j].matrix()
            pair = est.pair(frames[i].image, frames[j].image, Ki, Kj)
            X, uv = depth_prior.triangulate_flow(pair.fwd, pair.fwd_valid, c2w[i], c2w[j], Ki, Kj)
            _, z = project(X, c2w[i], Ki)
            sparse.append((uv, z))
            pts.append(X)
            px = np.clip(uv.astype(int), 0, [frames[i].image.shape[1] - 1, frames[i].image.shape[0] - 1])
            cols.append(frames[i].image[px[:, 1], px[:, 0]])
            report((i + 1) / n, f"triangulated frame {i + 1}/{n}: {len(X)} points")
        run.report["poses"]["triangulated_points"] = int(sum(len(p) for p in pts))
    times = posed.times if posed.times is not None else _times(frames)
    return Capture(frames, list(c2w), posed.intrinsics, times, np.concatenate(pts), np.concatenate(cols), sparse,
                   posed.bounds)


def _common_stages(cap: Capture, out: Path, opt: PrepareOptions, est: FlowEstimator, run: _Run, kind: str) -> dict:
    say = run.progress
    images = [f.image for f in cap.frames]
    n = len(images)
    names = [f"{k:05d}" for k in range(n)]
    for k, img in enumerate(images):
        write_rgb(out / "images" / f"{names[k]}.png", img)

    with run.stage("flow"):
        pairs = _pairs(images, cap.intrinsics, est, sub(say, "flow", 0.55, 0.7))
        h, w = images[0].shape[:2]
        none_flow, none_valid = np.zeros((h, w, 2), np.float16), np.zeros((h, w), bool)
        for k in range(n):
            fwd = pairs[k] if k < n - 1 else None
            bwd = pairs[k - 1] if k > 0 else None
            write_npz(out / "flow" / f"{names[k]}.npz",
                      flow_fwd=fwd.fwd.astype(np.float16) if fwd else none_flow,
                      fwd_valid=fwd.fwd_valid if fwd else none_valid,
                      flow_bwd=bwd.bwd.astype(np.float16) if bwd else none_flow,
                      bwd_valid=bwd.bwd_valid if bwd else none_valid)
        run.report["flow"] = {"method": est.name, "consistent_fraction": round(float(np.mean(
            [p.fwd_valid.mean() for p in pairs] + [p.bwd_valid.mean() for p in pairs])), 4)}

    with run.stage("depth"):
        t_depth = time.perf_counter()
        chosen = (None if opt.depth_model == DEPTH_NONE else depth_models.best_installed()
                  if opt.depth_model == DEPTH_AUTO else depth_models.resolve(opt.depth_model))
        try:
            mono = depth_models.load(chosen) if chosen else None
        except PrepareError as e:
            if opt.depth_model != DEPTH_AUTO:
                raise
            # the store's model is broken (a half-finished download): a studio's clip still prepares
            run.report["warnings"].append(f"the depth model {chosen.name} in the model store could not be loaded "
                                          f"({e.cause}); the depth prior is the SfM points")
            chosen, mono = None, None
        source = mono.name if mono else ("sfm-points" if run.report["poses"]["source"] == "colmap"
                                         else "triangulated-flow")
        depths = []
        (out / "depth").mkdir(exist_ok=True)
        for k in range(n):
            uv, z = cap.sparse[k]
            d = (depth_prior.monocular_depth(mono, images[k], uv, z) if mono
                 else depth_prior.densify(uv, z, w, h)).astype(np.float32)
            np.save(out / "depth" / f"{names[k]}.npy", d)
            depths.append(d)
            say("depth", 0.7 + 0.1 * (k + 1) / n, f"depth prior {k + 1}/{n}")
        points = round(float(np.mean([len(s[1]) for s in cap.sparse])), 1)
        run.report["depth_prior"] = {"source": source, "sparse_points_per_frame": points,
                                     "model_path": str(chosen.path) if chosen else None,
                                     "seconds": round(time.perf_counter() - t_depth, 3)}

    with run.stage("motion_masks"):
        masked, masks_kept = [], []
        for k in range(n):
            m = clean_mask(_frame_motion(k, cap, pairs, depths[k], opt), opt.mask_dilate_px)
            write_mask(out / "masks" / f"{names[k]}.png", m)
            masks_kept.append(m)
            if mono is None:  # interpolated from static points, the prior gives a mover the depth behind it
                np.save(out / "depth" / f"{names[k]}.npy", np.where(m, np.nan, depths[k]).astype(np.float32))
            masked.append(m.mean())
            say("motion_masks", 0.8 + 0.1 * (k + 1) / n, f"motion mask {k + 1}/{n}")
        run.report["motion_masks"] = {"method": "epipolar+rigid-flow+three-view",
                                      "masked_fraction": round(float(np.mean(masked)), 4)}
        run.report["depth_prior"]["inside_motion_masks"] = "learned prior" if mono else "none (static points only)"
        if mono is None and np.mean(masked) > 0.005:
            run.report["warnings"].append(
                "no depth model was installed, so nothing tells how far away the moving subject is: it will look "
                "right from the cameras that filmed it, but may drift or fade in views far from them. A monocular "
                "depth model tells it: on a BulletTime server, ask its administrator to add one to the worker "
                "hosts' model store (`bullettime models` there prints the command for each), then upload the clip "
                "again; on your own machine, run `bullettime models` and prepare again")

    with run.stage(SUBJECT_STAGE):
        subject = _subject_masks(cap, images, pairs, masks_kept, opt, run)
        if subject is not None:
            for k in range(n):
                write_mask(out / SUBJECT_STAGE / f"{names[k]}.png", subject[k])
            write_rgb(out / SUBJECT_STAGE / SUBJECT_SHEET, segment_sheet(images, subject))

    with run.stage("bounds"):
        if cap.bounds is not None:
            near_far = [tuple(map(float, b)) for b in cap.bounds]
        else:
            near_far = [depth_bounds(z) if len(z) >= 5 else depth_bounds(d.ravel()) for (uv, z), d in
                        zip(cap.sparse, depths)]
        near, far = min(b[0] for b in near_far), max(b[1] for b in near_far)
        norm = normalization(np.stack(cap.c2w), near)
        run.report["bounds"] = {"near": near, "far": far, "scale": norm["scale"]}

    with run.stage("write"):
        write_ply(out / "sparse" / "points3D.ply", cap.points, cap.colors)
        shared = all(i == cap.intrinsics[0] for i in cap.intrinsics)
        full_size = next(([f.full.shape[1], f.full.shape[0]] for f in cap.frames if f.full is not None), None)
        frames_json = []
        for k, f in enumerate(cap.frames):
            entry = {"file_path": f"images/{names[k]}.png", "transform_matrix": np.asarray(cap.c2w[k]).tolist(),
                     "time": float(cap.times[k]), "frame_index": int(f.source_index),
                     "timestamp": float(f.timestamp), "near": near_far[k][0], "far": near_far[k][1],
                     "flow_path": f"flow/{names[k]}.npz", "mask_path": f"masks/{names[k]}.png",
                     "depth_file_path": f"depth/{names[k]}.npy"}
            if subject is not None:
                entry["subject_mask_path"] = f"{SUBJECT_STAGE}/{names[k]}.png"
            if f.source_name:
                entry["source_name"] = f.source_name
            if f.full is not None:  # the frame at the clip's own size: what textured renders above the working
                # size draw from
                write_rgb(out / "images_full" / f"{names[k]}.png", f.full)
                entry["full_file_path"] = f"images_full/{names[k]}.png"
            if not shared:
                entry.update(cap.intrinsics[k].to_json())
            frames_json.append(entry)
        transforms = {"camera_model": "PINHOLE", **(cap.intrinsics[0].to_json() if shared else {}),
                      "frames": frames_json, "near": near, "far": far, "normalization": norm,
                      "ply_file_path": "sparse/points3D.ply", "input_kind": kind,
                      "depth_prior": run.report["depth_prior"]["source"], "flow_method": est.name,
                      **({"full_size": full_size} if full_size else {})}
        write_json(out / "transforms.json", transforms)
    return {"frames": n, "width": w, "height": h, "transforms": "transforms.json"}
