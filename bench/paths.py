"""How a preset camera path sits against the cameras that saw the scene (issue 20: a shot that leaves the
seen region renders streaks).

    python bench/paths.py SCENE [SCENE ...] [--preset bullet] [--frames 48] [--extend 0]

SCENE: a prepared scene (its transforms.json). For each it prints the capture's kind (an orbit about its focus
point, or a track: see nsff_core.shots.looks_at_focus), the distance the cameras travelled against the
span of their main axis (a back-and-forth capture travels several times its span), and for the path: the share
of its cameras inside the captured extent along the sweep, the largest distance from a path camera to the
nearest captured one (as a share of the captured span), the steps it backs up, and the largest angle between
a path camera's viewing direction and the nearest captured camera's.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nsff_core.camera_paths import scene_cameras  # noqa: E402
from nsff_core.shots import SWEEP_EXTEND, Shot, capture_kind, shot_path  # noqa: E402


def geometry(c2w: np.ndarray, path: np.ndarray) -> dict:
    """Figures of a path's cameras [F, 4, 4] against the captured c2w [N, 4, 4]."""
    c, p = c2w[:, :3, 3], path[:, :3, 3]
    mean = c.mean(0)
    axis = np.linalg.svd(c - mean)[2][0]
    u, uq = (c - mean) @ axis, (p - mean) @ axis
    span = float(np.ptp(u)) or 1.0
    dist = np.linalg.norm(p[:, None] - c[None], axis=-1)  # [F, N]
    nearest = dist.argmin(1)
    view_c, view_p = -c2w[nearest, :3, 2], -path[:, :3, 2]
    turn = np.degrees(np.arccos(np.clip((view_c * view_p).sum(-1), -1, 1)))
    steps = np.diff(uq) * np.sign(uq[-1] - uq[0])
    return {"inside": float(((uq >= u.min() - 1e-6 * span) & (uq <= u.max() + 1e-6 * span)).mean()),
            "nearest": float(dist.min(1).max() / span), "backs_up": int((steps < 0).sum()),
            "view_deg": float(turn.max()), "travelled": float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()),
            "span": span}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--preset", default="bullet")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--extend", type=float, default=SWEEP_EXTEND)
    a = ap.parse_args()
    print(f"| scene | cameras | kind | travelled / span | {a.preset} inside | farthest from a camera | backs up "
          "| view off the nearest camera |\n|---|---|---|---|---|---|---|---|")
    for scene in a.scenes:
        c2w, times, intr = scene_cameras(scene)
        kind = capture_kind(c2w, intr)
        g = geometry(c2w, shot_path(Shot(a.preset, frames=a.frames, extend=a.extend), c2w, times, intr).c2w)
        print(f"| {scene} | {len(c2w)} | {kind} | {g['travelled']:.1f} / {g['span']:.1f} | {g['inside']:.0%} | "
              f"{g['nearest']:.0%} of the span | {g['backs_up']} steps | {g['view_deg']:.1f} deg |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
