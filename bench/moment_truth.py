"""The designer's frozen moment against a synthetic capture's truth (issue 47 item 4):

    .venv/bin/python bench/moment_truth.py RUN CAPTURE

RUN: a run trained on a synthetic scene (bench/subject_layer.py train), with its sources; CAPTURE: the generator's
capture it was prepared from (train/, held_out/, orbit/ with gt/ depth and movers' masks), e.g.
bench/out/synthetic_256x144_36_studio_frames_only. The run's moment is baked again by the code checked out (into
a temporary copy of its sources; the run is not touched) and printed:
- its static points, the share within 5% of the true depth of some training frame, and those that lie on a mover
  (within 5% of the true depth inside the true movers' mask of some training frame): pieces of the subject that
  the static layer would draw as a second copy of it;
- its holes: the share of a view's pixels that no point covers, points drawn 2 px wide (as the page draws the
  static ones) at the capture's size, no depth test: at the first, middle and last training camera (the static
  layer and the moving layer of that frame), and of the static layer alone at the first, middle and last
  held-out view and frozen-orbit view.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nsff_core.cameras import Intrinsics, project  # noqa: E402
from nsff_core.files import read_json  # noqa: E402
from nsff_core.moment import MOMENT, POINT_PX, covered, decode_blocks, write_moment  # noqa: E402
from nsff_core.novel_views import load_trained_model  # noqa: E402

SURFACE = 0.05  # relative depth within which a point is on the true surface


def views(capture: Path, split: str) -> tuple[Intrinsics, list[str], list[np.ndarray]]:
    tf = json.loads((capture / split / "transforms.json").read_text())
    intr = Intrinsics(fx=tf["fl_x"], fy=tf["fl_y"], cx=tf["cx"], cy=tf["cy"], width=tf["w"], height=tf["h"])
    return intr, [Path(f["file_path"]).stem for f in tf["frames"]], [np.array(f["transform_matrix"]) for f in
                                                                    tf["frames"]]


def on_truth(points: np.ndarray, intr: Intrinsics, c2ws: list[np.ndarray], gts: list) -> tuple[np.ndarray, np.ndarray]:
    """([P] on some frame's true surface, [P] on some frame's true mover)."""
    surface, mover = np.zeros(len(points), bool), np.zeros(len(points), bool)
    for c2w, gt in zip(c2ws, gts):
        uv, z = project(points, c2w, intr.matrix())
        front = z > 1e-9
        u, v = np.floor(np.where(front[:, None], uv, -1.0)).astype(np.int64).T
        idx = np.flatnonzero(front & (u >= 0) & (v >= 0) & (u < intr.width) & (v < intr.height))
        d = gt["depth"][v[idx], u[idx]]
        near = np.abs(z[idx] - d) < SURFACE * d
        surface[idx[near]] = True
        mover[idx[near & gt["dynamic"][v[idx], u[idx]]]] = True
    return surface, mover


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("capture", type=Path)
    a = ap.parse_args()
    model = load_trained_model(a.run)
    meta = model.meta
    with tempfile.TemporaryDirectory() as tmp:
        sources = Path(tmp) / "sources"
        shutil.copytree(a.run / "sources", sources, ignore=shutil.ignore_patterns(MOMENT), symlinks=True)
        t0 = time.perf_counter()
        write_moment(sources, meta.world_cameras(), float(meta.normalization["scale"]), meta.frame_intrinsics)
        bake = time.perf_counter() - t0
        index = read_json(sources / MOMENT / "moment.json")
        static = decode_blocks((sources / MOMENT / "static.bin").read_bytes())[0]["points"].astype(np.float64)
        intr, names, c2ws = views(a.capture, "train")
        gts = [np.load(a.capture / "train" / "gt" / f"{n}.npz") for n in names]
        surface, mover = on_truth(static, intr, c2ws, gts)
        print(f"{a.run.name}: baked in {bake:.2f} s; {len(static)} static points, {surface.mean():.3f} on a true "
              f"surface, {int(mover.sum())} on a mover ({mover.mean():.4f})")
        row = []
        for j in (0, len(names) // 2, len(names) - 1):
            own = next(f for f in index["frames"] if f["name"] == names[j] and "+" not in f["file"])
            moving = decode_blocks((sources / MOMENT / own["file"]).read_bytes())[0]["points"].astype(np.float64)
            row.append(1 - covered(np.concatenate([static, moving]), c2ws[j], intr, POINT_PX).mean())
        print("holes at the first / middle / last training camera: " + " / ".join(f"{h:.3f}" for h in row))
        for split in ("held_out", "orbit"):
            intr, _, cams = views(a.capture, split)
            holes = [1 - covered(static, cams[k], intr, POINT_PX).mean() for k in (0, len(cams) // 2, len(cams) - 1)]
            print(f"static holes at the first / middle / last {split} view: " + " / ".join(f"{h:.3f}" for h in holes))


if __name__ == "__main__":
    main()
