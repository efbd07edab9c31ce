"""The subject survives (issue 19): after a short real training run, the moving subject is in the novel views.
(The same run shows that training learns: its held-out views are well above the mean colour's.)

A synthetic set whose movers are textured spheres, prepared from its known poses (the classical depth prior,
no depth weights). The held-out views (same times, other angles) are rendered; on the movers' own pixels (the
generator's exact masks) the render must beat, by a clear margin, the set without its movers (what a vanished
subject would look like) and the model's own static-only render of the same view (a subject smeared into the
static scene, or left out of both fields, scores no better than that). Before the fixes of issue 19 the
render and the static-only render scored alike there (14.69 against 14.63 dB; after them 15.12 against 12.89).
"""
from __future__ import annotations

import numpy as np
import pytest

from nsff_core.config import Config, apply_overrides, preset
from nsff_core.evaluation import evaluate, mean_colour_baseline, read_views
from nsff_core.novel_views import load_trained_model, render_view
from nsff_core.prepare.options import FrameSelection
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.synthetic import SyntheticConfig, generate
from nsff_core.trainer import Trainer, read_log

pytestmark = pytest.mark.long

SET = SyntheticConfig(width=128, height=72, frames=16, held_out_every=4, orbit_frames=6, blur_subframes=3,
                      texture_detail=0.5)
VANISHED_MARGIN_DB = 3.0
BASELINE_MARGIN_DB = 2.5  # about half the mean colour's squared error
STATIC_MARGIN_DB = 1.5


def movers_psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    return float(-10 * np.log10(max(float(((img - ref) ** 2)[mask].mean()), 1e-10)))


def test_the_moving_subject_is_in_the_held_out_views(tmp_path):
    generate(tmp_path / "capture", SET)
    prepare(tmp_path / "capture" / "train", tmp_path / "scene", PrepareOptions(selection=FrameSelection(height=None)))
    cfg = apply_overrides(preset("rfct-fast"), ["train.steps=900", "train.preview_every=1000000",
                                                 "train.checkpoint_every=1000000"])
    # the run's finish (textured sources, frozen moments, scores) is not what this test looks at: tests/test_training
    result = Trainer(tmp_path / "scene", tmp_path / "run", cfg).train(finish=False)
    # it learns: the loss falls, and the held-out views are well above the mean colour's
    assert result.step == 900 and result.stopped == "done"
    log = read_log(tmp_path / "run")
    assert log[-1]["step"] == 900 and np.mean([r["loss"] for r in log[-5:]]) < np.mean([r["loss"] for r in log[:5]])
    assert Config.load(tmp_path / "run" / "config.json") == cfg
    model = load_trained_model(tmp_path / "run")
    metrics = evaluate(model, tmp_path / "capture" / "held_out" / "transforms.json")
    baseline = mean_colour_baseline(tmp_path / "capture" / "train" / "transforms.json",
                                    tmp_path / "capture" / "held_out" / "transforms.json")
    print(f"held-out PSNR {metrics['mean']['psnr']:.2f} dB, the mean colour's {baseline:.2f}")
    views = read_views(tmp_path / "capture" / "held_out" / "transforms.json")
    assert len(metrics["views"]) == len(views) and metrics["mean"]["psnr"] > baseline + BASELINE_MARGIN_DB

    empty = {v["name"]: v["image"] for v in read_views(tmp_path / "capture" / "static" / "transforms.json")}
    rows = []
    for v in views:
        mask = np.load(tmp_path / "capture" / "held_out" / "gt" / f"{v['name']}.npz")["dynamic"]
        full = render_view(model, v["c2w"], v["intrinsics"], v["time"], "full")
        static = render_view(model, v["c2w"], v["intrinsics"], v["time"], "static")
        rows.append((movers_psnr(full, v["image"], mask), movers_psnr(empty[v["name"]], v["image"], mask),
                     movers_psnr(static, v["image"], mask)))
    render, vanished, static_only = np.mean(rows, 0)
    print(f"movers' pixels: render {render:.2f} dB, the set without movers {vanished:.2f}, static-only "
          f"{static_only:.2f}")
    assert render > vanished + VANISHED_MARGIN_DB, (render, vanished)
    assert render > static_only + STATIC_MARGIN_DB, (render, static_only)
