"""The `bullettime` command: one subcommand per stage; heavy imports happen inside each subcommand."""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from bullettime.bars import Bar


def _prepare_options(a):
    from nsff_core.prepare.options import FrameSelection, PrepareOptions, SubjectBox

    sel = FrameSelection(fps=a.fps, start=a.start, end=a.end, max_frames=a.max_frames,
                         height=None if a.height == 0 else a.height,
                         **({"target_frames": None} if a.all_frames else {}))
    return PrepareOptions(selection=sel, camera_model=a.camera_model, matching=a.matching,
                          flow_weights=a.flow_weights, depth_model=a.depth_model, force=a.force,
                          subject_box=SubjectBox.parse(a.subject_box) if a.subject_box else None)


def cmd_prepare(a) -> int:
    from nsff_core.prepare.errors import PrepareError
    from nsff_core.prepare.pipeline import prepare

    bar = Bar("prepare")
    try:
        report = prepare(a.input, a.out, _prepare_options(a), bar)
    except PrepareError as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 1
    bar.close()
    _print_prepare_summary(report, a.out)
    return 0


def _print_prepare_summary(report: dict, out) -> None:
    p = report["poses"]
    print(f"scene: {out}")
    print(f"  frames registered: {p['registered']}/{p['total']} ({100 * p['registered_fraction']:.0f}%), "
          f"poses from {p['source']}"
          + (f", mean reprojection error {p['mean_reprojection_error_px']:.2f} px" if "mean_reprojection_error_px"
             in p else ""))
    if p.get("registered_by_flow"):
        print(f"  {len(p['registered_by_flow'])} of them placed by tracking COLMAP's points with optical flow "
              f"(reprojection error {p['flow_registration_error_px']:.2f} px)")
    if p.get("failed_frames"):
        print(f"  failed to register: {', '.join(p['failed_frames'])}")
    print(f"  flow: {report['flow']['method']}; depth prior: {report['depth_prior']['source']}; "
          f"moving pixels: {100 * report['motion_masks']['masked_fraction']:.1f}%")
    subject = report.get("subject", {})
    if subject.get("seed") in ("box", "fixation"):
        how = "your box" if subject["seed"] == "box" else "where the cameras aim"
        by = " by what moves in it (GrabCut could not part it from the background)" \
            if subject.get("box_by") == "motion" else ""
        print(f"  the subject: found from {how} (frame {subject['seed_frame']}){by}, "
              f"{100 * subject['subject_fraction']:.1f}% of the pixels; silhouettes in {Path(out) / 'subject'}")
    elif subject:
        print(f"  the subject: not found ({subject['why_none']}); the moving pixels stand for it "
              "(--subject-box marks it)")
    print(f"  took {report['timings_s']['total']:.1f} s; report: {Path(out) / 'report.json'}")
    for w in report["warnings"]:
        print(f"  warning: {w}")


def cmd_synthetic(a) -> int:
    from dataclasses import replace

    from nsff_core.synthetic import STUDIO, SyntheticConfig, generate

    bar = Bar("synthetic")
    base = STUDIO if a.scene_set == "studio" else SyntheticConfig(set=a.scene_set)
    meta = generate(a.out, replace(base, width=a.width, height=a.height, frames=a.frames, seed=a.seed), bar)
    bar.close()
    print(f"synthetic capture in {a.out}: {meta['frames']} frames, clip {Path(a.out) / 'clip.mp4'}")
    return 0


def cmd_models(a) -> int:
    from nsff_core.prepare.depth_models import listing

    print(listing())
    return 0


def cmd_config(a) -> int:
    from nsff_core.config import describe, key_help, preset

    cfg = preset(a.preset)
    rows, helps = describe(cfg), key_help(cfg)
    width = max(len(k) for k, _, _ in rows)
    print(f"# preset {a.preset}: every key, its value, what `--set KEY=VALUE` (the API's config=) may set, and "
          "what it means")
    for key, value, allowed in rows:
        shown = str(value).lower() if isinstance(value, bool) else value
        what = f"  # {helps[key]}" if key in helps else ""
        print(f"{key:<{width}} = {shown!s:<12} {allowed:<24}{what}".rstrip())
    return 0


def cmd_train(a) -> int:
    from nsff_core.config import DEFAULT_PRESET, apply_overrides, preset
    from nsff_core.progress import TRAIN_PHASES, phased
    from nsff_core.scene_data import SceneError
    from nsff_core.trainer import RunError, Trainer

    if a.resume and (a.set or a.preset):
        print("error: a resumed run keeps its saved config.json; drop --preset/--set (only --steps or --minutes "
              "may change)", file=sys.stderr)
        return 2
    bar = None
    try:
        cfg = None if a.resume else apply_overrides(preset(a.preset or DEFAULT_PRESET), a.set)
        bar = Bar("train")
        trainer = Trainer(a.scene, a.out, cfg, resume=a.resume, device=a.device, progress=phased(bar, TRAIN_PHASES))
        result = trainer.train(steps=a.steps, minutes=a.minutes)
    except (RunError, SceneError, ValueError) as e:
        if bar is not None:
            bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    bar.close()
    print(f"run: {result.run_dir} stopped ({result.stopped}) at step {result.step}; checkpoint {result.checkpoint}")
    if result.quality:
        q = result.quality
        field = f"; the fields' colours only: {quality_line(q['field_only'])}" if q.get("field_only") else ""
        print(f"held-out frames {', '.join(q['names'])}: {'textured ' if q.get('textured') else ''}"
              f"{quality_line(q)}{field}")
        if sweep := q.get("subject_sweep"):
            print(f"the subject along a frozen sweep: drawn whole in {sweep['coverage']:.0%} of {sweep['views']} "
                  f"views, opacity {sweep['opacity']:.2f}" + (f"; warning: {sweep['warning']}" if sweep["warning"]
                                                              else ""))
    if result.stopped == "signal":
        print(f"  continue with: bullettime train {a.scene} --out {a.out} --resume", file=sys.stderr)
        return 143
    return 0


def quality_line(q: dict) -> str:
    """`score_held_out`'s figures in one line."""
    lp = q["lpips"] if isinstance(q["lpips"], str) else f"{q['lpips']:.3f}"
    moving = "no moving pixels" if q["psnr_moving"] is None else f"{q['psnr_moving']:.2f} dB on moving pixels"
    return f"PSNR {q['psnr']:.2f} dB ({moving}), SSIM {q['ssim']:.3f}, LPIPS {lp}"


def _load_path(a, model, sources=None):
    """The camera path to render: a studio's JSON, or a preset built from the run's own cameras; at the size --size
    asks for (`shots.size_asked`: by default the clip's own for a preset, where the run's sources hold its frames
    at that size)."""
    from nsff_core.camera_paths import read_camera_path
    from nsff_core.shots import output_size, shot_path, size_asked

    meta = model.meta
    cp = read_camera_path(a.path) if a.path else shot_path(_shot(a), meta.world_cameras(), meta.times, meta.intrinsics)
    source = sources.full_size if sources is not None else None
    asked = size_asked(a.size, posted_path=bool(a.path), preset_sized=False)  # a preset here has no size of its own
    w, h = output_size(asked, (cp.width, cp.height), (meta.intrinsics.width, meta.intrinsics.height), source)
    return dataclasses.replace(cp, width=w, height=h)


def _texture_option(p) -> None:
    p.add_argument("--field-only", action="store_true",
                   help="colours from the trained fields only, not drawn from the clip's frames (softer; the default "
                        "textures every surface the frames see)")


def _renderer_option(p) -> None:
    from nsff_core.config import RENDERERS

    p.add_argument("--renderer", default=RENDERERS[0], choices=RENDERERS,
                   help="how a textured full render is drawn: rasterised from the run's baked geometry (the "
                        "default: 20-30x faster, the moving subject drawn from its own frames) or ray-marched "
                        "through the trained fields (the reference)")


def _samples_option(p) -> None:
    p.add_argument("--samples", type=int, default=0,
                   help="samples a ray, 4 to 256 (default: the run's own, 8 for rfct-fast): fewer renders a "
                        "quicker preview, more a cleaner final shot")


def cmd_path(a) -> int:
    from nsff_core.camera_paths import scene_cameras, write_camera_path
    from nsff_core.shots import shot_path

    c2w, times, intr = scene_cameras(a.scene)
    cp = shot_path(_shot(a), c2w, times, intr)
    write_camera_path(a.out, cp)
    print(f"camera path '{a.preset}' with {len(cp)} frames: {a.out}")
    return 0


def _sources(a, model, bar):
    """The run's source frames for a textured render (written first for a run that lacks them), or None with
    --field-only."""
    from nsff_core.sources import ensure_sources

    return None if a.field_only else ensure_sources(a.run, model, bar)


def cmd_render(a) -> int:
    out = Path(a.out)
    if out.exists() and any(out.iterdir()) and not a.force:
        print(f"error: {out} is not empty; choose a new --out (or pass --force to replace it)", file=sys.stderr)
        return 2
    if not a.path and not a.preset:
        print("error: give --path PATH.json (a nerfstudio camera path) or --preset NAME", file=sys.stderr)
        return 2
    # torch from here on (seconds to import): a mistyped command is told before
    from nsff_core.camera_paths import CameraPathError, write_camera_path
    from nsff_core.novel_views import load_trained_model, render_path, shot_renderer
    from nsff_core.sources import SourcesError

    bar = Bar("render")
    try:
        model = load_trained_model(a.run, a.device, render_samples=a.samples)
        sources = _sources(a, model, bar)
        cp = _load_path(a, model, sources)
    except (FileNotFoundError, CameraPathError, ValueError, SourcesError) as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_camera_path(out / "camera_path.json", cp)
    result = render_path(model, cp, out, a.mode, progress=bar, sources=sources, renderer=a.renderer)
    bar.close()
    how = "the fields' colours only" if sources is None else \
        f"textured from the clip's frames, {shot_renderer(a.renderer, a.mode, sources)}"
    print(f"rendered {len(result.frames)} frames ({a.mode}, {cp.width}x{cp.height}, {how}) to {out / 'frames'}; "
          f"video {result.video}")
    return 0


def cmd_eval(a) -> int:
    from nsff_core.evaluation import evaluate
    from nsff_core.files import write_json
    from nsff_core.novel_views import load_trained_model
    from nsff_core.sources import SourcesError

    bar = Bar("eval")
    try:
        model = load_trained_model(a.run, a.device, render_samples=a.samples)
        metrics = evaluate(model, a.views, a.mode, a.render_dir, bar, sources=_sources(a, model, bar))
    except (FileNotFoundError, ValueError, SourcesError) as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    bar.close()
    write_json(a.out, metrics)

    def line(m: dict) -> str:
        lp = m["lpips"] if isinstance(m["lpips"], str) else f"{m['lpips']:.4f}"
        return f"PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f}, LPIPS {lp}"
    n = len(metrics["views"])
    if metrics["textured"]:
        print(f"{n} views, textured: {line(metrics['mean'])}; the fields' colours only: "
              f"{line(metrics['field_only']['mean'])}; {a.out}")
    else:
        print(f"{n} views, the fields' colours only: {line(metrics['mean'])}; {a.out}")
    return 0


def cmd_demo(a) -> int:
    """The main job on embedded defaults, over HTTP: serve + worker, sample clip -> scene -> bullet-time shot."""
    from bullettime.demo import DemoError, run_demo

    try:
        run_demo(Path(a.out), a.minutes, a.frames, url=a.url, api_key=a.api_key)
    except DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


def cmd_serve(a) -> int:
    from bullettime.serve import serve

    from worker.settings import Settings

    return serve(a.host, a.port, a.storage or Settings.from_env().storage, a.workers, a.queues)


def cmd_worker(a) -> int:
    from worker.connection import running_embedded_url
    from worker.runner import run_worker
    from worker.settings import Settings

    settings = Settings.from_env(**({"storage": a.storage} if a.storage else {}))
    queues = [q.strip() for q in a.queues.split(",") if q.strip()]
    if not queues or any(q not in ("cpu", "gpu") for q in queues):
        print(f"error: --queues takes cpu, gpu or cpu,gpu; got {a.queues!r}", file=sys.stderr)
        return 2
    # a bucket has no folder to find an embedded Redis through: StorageError, saying REDIS_URL is needed
    url = settings.redis_url or running_embedded_url(settings.storage_root)
    if not url:
        print(f"error: no Redis: set REDIS_URL, or start `bullettime serve --storage {settings.storage}` first (its "
              "embedded Redis is then found through the storage folder)", file=sys.stderr)
        return 2
    run_worker(url, queues, settings, burst=a.burst, name=a.name)
    return 0


def cmd_keys(a) -> int:
    from worker.connection import connect, redis_for
    from worker.records import Records
    from worker.settings import Settings

    settings = Settings.from_env(**({"storage": a.storage} if a.storage else {}))
    with redis_for(settings) as url:
        records = Records(connect(url))
        if a.action == "create":
            if not a.name:
                print("error: give the key a name: bullettime keys create NAME", file=sys.stderr)
                return 2
            try:
                secret, rec = records.create_key(a.name, a.tenant)
            except ValueError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            print(f"API key {rec['name']!r} for tenant {rec['tenant']!r} (shown once, only its hash is kept):")
            print(secret)
            print(f"webhook signing secret of tenant {rec['tenant']!r}: {records.webhook_secret(rec['tenant'])}")
        elif a.action == "list":
            for k in records.list_keys():
                print(f"{k['name']}\ttenant={k['tenant']}\tcreated={time.strftime('%Y-%m-%d %H:%M', time.gmtime(k['created_at']))}")
        elif not a.name or not records.revoke_key(a.name):
            print(f"error: no key named {a.name!r}; `bullettime keys list` shows them", file=sys.stderr)
            return 2
        else:
            print(f"revoked {a.name!r}")
    return 0


def _path_options(p, required: bool) -> None:
    from nsff_core.shots import SHOT_PRESETS, Shot

    p.add_argument("--preset", required=required, choices=SHOT_PRESETS, help="a path made from the scene's own cameras")
    p.add_argument("--time", type=float, default=Shot.time, help="frozen time (bullet, spiral) or start time (slowmo)")
    p.add_argument("--time-end", type=float, help="slowmo: the time reached at the end")
    p.add_argument("--frames", type=int, default=Shot.frames)
    p.add_argument("--fps", type=float, default=Shot.fps)


def _shot(a):
    from nsff_core.shots import Shot

    return Shot(a.preset, frames=a.frames, fps=a.fps, time=a.time, time_end=a.time_end)


def build_parser() -> argparse.ArgumentParser:
    from nsff_core.config import DEFAULT_PRESET, RENDER_MODES, TRAINING_PRESETS
    from nsff_core.prepare.options import CAMERA_MODELS, DEPTH_AUTO, FrameSelection
    from nsff_core.shots import MAX_SOURCE_SIDE
    from nsff_core.synthetic import SyntheticConfig
    from nsff_core.synthetic.config import SETS

    p = argparse.ArgumentParser(prog="bullettime", description="Bullet-time shots from one moving camera.")
    s = p.add_subparsers(dest="command", required=True)

    pr = s.add_parser("prepare", help="turn a clip, frames or a posed capture into a training-ready scene")
    pr.add_argument("input", help="video file, folder of frames, or folder with transforms.json / poses_bounds.npy")
    pr.add_argument("--out", required=True, help="scene folder to create")
    pr.add_argument("--fps", type=float, help="subsample the clip to this frame rate")
    pr.add_argument("--max-frames", type=int, help="keep at most this many frames, spread over the clip (default: "
                    "without --fps, every k-th frame, about 30)")
    pr.add_argument("--all-frames", action="store_true", help="keep every frame (without --fps or --max-frames)")
    pr.add_argument("--start", type=float, help="first second to use")
    pr.add_argument("--end", type=float, help="last second to use")
    pr.add_argument("--height", type=int, default=FrameSelection.height,
                    help="working height in pixels (0: source size)")
    pr.add_argument("--camera-model", default=CAMERA_MODELS[0], choices=CAMERA_MODELS)
    pr.add_argument("--matching", default="auto", choices=["auto", "sequential", "exhaustive"])
    pr.add_argument("--flow-weights", help="local TorchScript optical-flow model (default: OpenCV DIS)")
    pr.add_argument("--depth-model", default=DEPTH_AUTO,
                    help="monocular depth model of the depth prior: auto (the best in the local model store, "
                         "`bullettime models`; the SfM points without one), none (the SfM points), a model's name in "
                         "the store, or the path of a Hugging Face model folder or a TorchScript .pt file")
    pr.add_argument("--subject-box", metavar="TIME,X0,Y0,X1,Y1",
                    help="a box around the subject: the frame nearest TIME seconds, its corners as fractions of the "
                         "frame (e.g. 1.5,0.3,0.2,0.7,0.95); without it the subject is found where the cameras aim")
    pr.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    pr.set_defaults(func=cmd_prepare)

    sy = s.add_parser("synthetic", help="generate a synthetic bullet-time capture with ground truth")
    sy.add_argument("out")
    for name in ("width", "height", "frames", "seed"):
        sy.add_argument(f"--{name}", type=int, default=getattr(SyntheticConfig, name))
    sy.add_argument("--scene-set", choices=SETS, default=SyntheticConfig.set,
                    help="room: movers in front of and behind the point a 40-degree arc looks at; studio: a subject "
                    "at the point a 100-degree arc circles, standing on the floor and jumping once")
    sy.set_defaults(func=cmd_synthetic)

    tr = s.add_parser("train", help="train NSFF-RFCT on a prepared scene")
    tr.add_argument("scene", help="a scene folder made by `bullettime prepare`")
    tr.add_argument("--out", required=True, help="run folder (new, or an existing run with --resume)")
    tr.add_argument("--preset", choices=TRAINING_PRESETS, help=f"training preset (default {DEFAULT_PRESET})")
    tr.add_argument("--steps", type=int, help="total steps (default: the preset's)")
    tr.add_argument("--minutes", type=float, help="train for this much wall time instead")
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. loss.dy=0.02 (repeatable; `bullettime config` lists them)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    tr.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1 ...")
    tr.set_defaults(func=cmd_train)

    mo = s.add_parser("models", help="the depth models in the local model store, and how to add one (with licences)")
    mo.set_defaults(func=cmd_models)

    co = s.add_parser("config", help="every training config key of a preset, its value and what --set may set")
    co.add_argument("--preset", choices=TRAINING_PRESETS, default=DEFAULT_PRESET)
    co.set_defaults(func=cmd_config)

    pa = s.add_parser("path", help="write a preset camera path (nerfstudio JSON) from a scene's cameras")
    pa.add_argument("scene", help="a prepared scene folder (or its transforms.json)")
    pa.add_argument("--out", required=True, help="camera-path JSON to write")
    _path_options(pa, required=True)
    pa.set_defaults(func=cmd_path)

    re_ = s.add_parser("render", help="render a camera path (or a preset) from a trained run")
    re_.add_argument("run")
    re_.add_argument("--path", help="nerfstudio camera-path JSON in the world frame of the scene's transforms.json")
    re_.add_argument("--out", required=True, help="folder for frames/ and video.mp4")
    _path_options(re_, required=False)
    re_.add_argument("--mode", default=RENDER_MODES[0], choices=RENDER_MODES)
    re_.add_argument("--size", help=f"source (the clip's own size, at most {MAX_SOURCE_SIDE} px on its long side, "
                     "textured from its full-size frames: the default for a preset), working (the scene's "
                     "working size: quicker, the render time grows with the pixels, e.g. 2.8x for 368x480 against "
                     "220x288), or WxH (even numbers); a --path keeps its own size without it")
    _texture_option(re_)
    _renderer_option(re_)
    _samples_option(re_)
    re_.add_argument("--device", default="auto")
    re_.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    re_.set_defaults(func=cmd_render)

    ev = s.add_parser("eval", help="PSNR / SSIM / LPIPS of a run on views with known poses and times")
    ev.add_argument("run")
    ev.add_argument("--views", required=True, help="transforms.json of the views (with a time per frame)")
    ev.add_argument("--out", required=True, help="metrics JSON to write")
    ev.add_argument("--mode", default=RENDER_MODES[0], choices=[m for m in RENDER_MODES if m != "depth"])
    ev.add_argument("--render-dir", help="also write the rendered views here")
    _texture_option(ev)
    _samples_option(ev)
    ev.add_argument("--device", default="auto")
    ev.set_defaults(func=cmd_eval)

    de = s.add_parser("demo", help="run the main job over HTTP on a generated sample clip")
    de.add_argument("--out", default="demo_output", help="folder for the demo's runs (a new subfolder each time)")
    de.add_argument("--minutes", type=float, default=4.0, help="training time")
    de.add_argument("--frames", type=int, default=48, help="frames of the bullet-time shot")
    de.add_argument("--url", help="use this running server instead of starting one (with --api-key)")
    de.add_argument("--api-key", default=os.environ.get("BULLETTIME_API_KEY"), help="key for --url")
    de.set_defaults(func=cmd_demo)

    storage_help = ("storage shared by API and workers: a folder, or s3://BUCKET/PREFIX with REDIS_URL and the AWS "
                    "variables (env BULLETTIME_STORAGE, default bullettime_data)")
    se = s.add_parser("serve", help="the HTTP API, with an embedded Redis (no REDIS_URL) and local workers")
    se.add_argument("--host", default="127.0.0.1")
    se.add_argument("--port", type=int, default=8000)
    se.add_argument("--storage", help=storage_help)
    se.add_argument("--workers", type=int, default=1, help="local worker processes (0: run workers elsewhere)")
    se.add_argument("--queues", default="cpu,gpu", help="queues the local workers take")
    se.set_defaults(func=cmd_serve)

    wo = s.add_parser("worker", help="a queue worker (REDIS_URL): prepare on cpu, train and render on gpu")
    wo.add_argument("--queues", default="cpu,gpu", help="cpu, gpu or cpu,gpu (a CPU-only host can serve both)")
    wo.add_argument("--storage", help=storage_help)
    wo.add_argument("--name", help="worker name (default: RQ's)")
    wo.add_argument("--burst", action="store_true", help="exit once the queues are empty")
    wo.set_defaults(func=cmd_worker)

    ke = s.add_parser("keys", help="API keys: create NAME, list, revoke NAME")
    ke.add_argument("action", choices=["create", "list", "revoke"])
    ke.add_argument("name", nargs="?")
    ke.add_argument("--tenant", help="the tenant the key acts for (default: the key's name)")
    ke.add_argument("--storage", help=storage_help)
    ke.set_defaults(func=cmd_keys)
    return p


def main(argv: list[str] | None = None) -> int:
    from worker.settings import StorageError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except StorageError as e:  # e.g. a bucket as the storage without REDIS_URL
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
