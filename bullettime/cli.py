"""The `bullettime` command: one subcommand per stage; heavy imports happen inside each subcommand."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


class _Bar:
    """Progress callbacks (stage, fraction, message) shown as a tqdm bar on a terminal, or as one line
    per stage in a log (a repainted bar would flood it)."""

    def __init__(self, desc: str):
        from tqdm import tqdm

        self._tty = sys.stderr.isatty()
        self._bar = tqdm(total=1000, desc=desc, bar_format="{desc} {percentage:3.0f}%|{bar}| {postfix}",
                         disable=not self._tty)
        self._stage = None

    def __call__(self, stage: str, fraction: float, message: str) -> None:
        if stage != self._stage:
            self._stage = stage
            self._bar.set_description(stage)
            if not self._tty:
                print(f"[{100 * fraction:3.0f}%] {stage}: {message}", file=sys.stderr, flush=True)
        self._bar.n = int(1000 * min(max(fraction, 0.0), 1.0))
        self._bar.set_postfix_str(message[:60])
        self._bar.refresh()

    def close(self):
        self._bar.close()


def _prepare_options(a):
    from nsff_core.prepare.frames import FrameSelection
    from nsff_core.prepare.pipeline import PrepareOptions

    sel = FrameSelection(fps=a.fps, start=a.start, end=a.end, max_frames=a.max_frames,
                         height=None if a.height == 0 else a.height)
    return PrepareOptions(selection=sel, camera_model=a.camera_model, matching=a.matching,
                          flow_weights=a.flow_weights, depth_weights=a.depth_weights, force=a.force)


def cmd_prepare(a) -> int:
    from nsff_core.prepare.errors import PrepareError
    from nsff_core.prepare.pipeline import prepare

    bar = _Bar("prepare")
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
    if p.get("failed_frames"):
        print(f"  failed to register: {', '.join(p['failed_frames'])}")
    print(f"  flow: {report['flow']['method']}; depth prior: {report['depth_prior']['source']}; "
          f"moving pixels: {100 * report['motion_masks']['masked_fraction']:.1f}%")
    print(f"  took {report['timings_s']['total']:.1f} s; report: {Path(out) / 'report.json'}")
    for w in report["warnings"]:
        print(f"  warning: {w}")


def cmd_synthetic(a) -> int:
    from nsff_core.synthetic import SyntheticConfig, generate

    bar = _Bar("synthetic")
    meta = generate(a.out, SyntheticConfig(width=a.width, height=a.height, frames=a.frames, seed=a.seed), bar)
    bar.close()
    print(f"synthetic capture in {a.out}: {meta['frames']} frames, clip {Path(a.out) / 'clip.mp4'}")
    return 0


def cmd_demo(a) -> int:
    """The main job on embedded defaults: a generated sample clip through every stage that exists."""
    from nsff_core.prepare.errors import PrepareError
    from nsff_core.prepare.pipeline import PrepareOptions, prepare
    from nsff_core.synthetic import SyntheticConfig, generate

    out = Path(a.out) / time.strftime("%Y%m%d-%H%M%S")
    print(f"demo: generating a sample bullet-time clip in {out / 'sample'}")
    bar = _Bar("synthetic")
    generate(out / "sample", SyntheticConfig(), bar)
    bar.close()
    print(f"demo: preparing the scene from {out / 'sample' / 'clip.mp4'}")
    bar = _Bar("prepare")
    try:
        report = prepare(out / "sample" / "clip.mp4", out / "scene", PrepareOptions(), bar)
    except PrepareError as e:
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 1
    bar.close()
    _print_prepare_summary(report, out / "scene")
    from nsff_core.prepare.quality import against_synthetic

    q = against_synthetic(out / "scene", out / "sample")
    print("  against ground truth: " + json.dumps({k: round(v, 4) for k, v in q.items() if isinstance(v, float)}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bullettime", description="Bullet-time shots from one moving camera.")
    s = p.add_subparsers(dest="command", required=True)

    pr = s.add_parser("prepare", help="turn a clip, frames or a posed capture into a training-ready scene")
    pr.add_argument("input", help="video file, folder of frames, or folder with transforms.json / poses_bounds.npy")
    pr.add_argument("--out", required=True, help="scene folder to create")
    pr.add_argument("--fps", type=float, help="subsample the clip to this frame rate")
    pr.add_argument("--max-frames", type=int, help="keep at most this many frames")
    pr.add_argument("--start", type=float, help="first second to use")
    pr.add_argument("--end", type=float, help="last second to use")
    pr.add_argument("--height", type=int, default=288, help="working height in pixels (0: source size)")
    pr.add_argument("--camera-model", default="SIMPLE_RADIAL", choices=["SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE"])
    pr.add_argument("--matching", default="auto", choices=["auto", "sequential", "exhaustive"])
    pr.add_argument("--flow-weights", help="local TorchScript optical-flow model (default: OpenCV DIS)")
    pr.add_argument("--depth-weights", help="local TorchScript monocular depth model (default: SfM points)")
    pr.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    pr.set_defaults(func=cmd_prepare)

    sy = s.add_parser("synthetic", help="generate a synthetic bullet-time capture with ground truth")
    sy.add_argument("out")
    sy.add_argument("--width", type=int, default=256)
    sy.add_argument("--height", type=int, default=144)
    sy.add_argument("--frames", type=int, default=36)
    sy.add_argument("--seed", type=int, default=0)
    sy.set_defaults(func=cmd_synthetic)

    de = s.add_parser("demo", help="run the main job on a generated sample clip")
    de.add_argument("--out", default="demo_output", help="folder for the demo's runs (a new subfolder each time)")
    de.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
