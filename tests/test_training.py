"""Real training on a tiny synthetic scene: every term runs, runs resume exactly, renders work (that training
learns is shown on a larger set, in tests/test_subject.py)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from nsff_core import losses as L
from nsff_core import rendering as vr
from nsff_core.checkpoints import is_checkpoint
from nsff_core.config import Config, apply_overrides, preset, resolve_schedule
from nsff_core.evaluation import score_held_out
from nsff_core.metrics import psnr
from nsff_core.novel_views import load_trained_model, render_at, render_frame, render_image, render_splatted
from nsff_core.prepare.options import FrameSelection
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.scene_data import SceneMeta
from nsff_core.sources import SourceFrames, ViewTexture, sources_state
from nsff_core.synthetic import SyntheticConfig, generate
from nsff_core.trainer import RunError, Trainer, read_log

pytestmark = pytest.mark.long

TINY = SyntheticConfig(width=96, height=54, frames=12, held_out_every=4, orbit_frames=6, blur_subframes=3,
                       texture_detail=0.35)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    """(capture, scene): a 96x54, 12-frame synthetic capture prepared with its known poses."""
    root = tmp_path_factory.mktemp("tiny")
    generate(root / "capture", TINY)
    prepare(root / "capture" / "train", root / "scene", PrepareOptions(selection=FrameSelection(height=None)))
    return root / "capture", root / "scene"


# Tests that look only at the training itself train with finish=False: a run's finish (the last preview, the
# textured renders' sources with their frozen moments, the held-out scores) is tested on its own below and in the
# service's end-to-end tests.
def tiny_config(name: str = "nsff-cpu", *overrides: str) -> Config:
    return apply_overrides(preset(name), ["train.preview_every=1000000000", "train.log_every=5", *overrides])


@pytest.mark.parametrize("name, extra", [("rfct-cpu", []), ("rfct-fast", []),
                                         ("rfct-fast", ["loss.depth_order=1", "loss.flow_chain=0.02"])])
def test_rfct_runs_every_term(tiny, tmp_path, name, extra):
    _, scene = tiny
    cfg = tiny_config(name, "model.kernel.start_step=3", "train.steps=6", "train.log_every=1", *extra)
    Trainer(scene, tmp_path / "run", cfg).train(finish=False)
    log = read_log(tmp_path / "run")
    first, last = log[0], log[-1]
    for term in ("cb", "pho", "pho_dynamic", "geo", "z", "dy", "ds", "disocc", "min_flow", "smooth_s",
                 "smooth_t", "entropy"):
        assert term in last and np.isfinite(last[term]), term
    assert "ali" not in first and "ali" in last  # the kernel switches on after its warm-up
    assert "cyc" not in last  # NSFF-RFCT drops the cycle loss with the kernel
    assert ("proposal" in last) == (name == "rfct-fast")  # only the fast presets sample from a proposal
    # the movers' depth order and the multi-frame L_geo: off in every preset (docs/subject.md), on when asked
    assert ("order" in last) == ("geo_chain" in last) == bool(extra)
    nsff = tiny_config("nsff-cpu", "train.steps=2", "train.log_every=1")
    Trainer(scene, tmp_path / "nsff", nsff).train(finish=False)
    row = read_log(tmp_path / "nsff")[-1]
    assert "cyc" in row and not {"ali", "dy", "ds"} & set(row)


def test_grid_regularisers_and_the_masked_static_loss_run(tiny, tmp_path):
    _, scene = tiny
    extra = ["loss.plane_tv=1e-3", "loss.plane_time_smooth=1e-3", "loss.plane_l1_time=1e-4", "loss.static_masked=1"]
    # a K-planes dynamic field (rfct-fast's own is an MLP), so both fields have planes
    cfg = tiny_config("rfct-fast", "model.dynamic.encoding=planes", "train.steps=4", "train.log_every=1", *extra)
    Trainer(scene, tmp_path / "fast", cfg).train(finish=False)
    log = read_log(tmp_path / "fast")
    for term in ("tv", "smooth_time_planes", "l1_time", "static"):
        assert all(np.isfinite(r[term]) for r in log), term
    # the space-time planes start at 1 (a static field): their terms are 0 until the first update moves them
    assert log[0]["l1_time"] == 0.0 and log[0]["smooth_time_planes"] == 0.0 and log[0]["tv"] > 0
    assert log[-1]["l1_time"] > 0 and log[0]["static"] > 0
    # frequency-encoded fields have no planes: only the masked static loss applies
    cpu = tiny_config("rfct-cpu", "train.steps=2", "train.log_every=1", *extra)
    Trainer(scene, tmp_path / "cpu", cpu).train(finish=False)
    row = read_log(tmp_path / "cpu")[-1]
    assert "static" in row and not {"tv", "smooth_time_planes", "l1_time"} & set(row)


def test_a_time_budget_ends_with_the_final_learning_rate(tiny, tmp_path):
    """The lr schedule is fitted to the budget from the measured step rate, and refitted as the rate changes:
    here the kernel switches on after 15 steps and makes every later step slower."""
    _, scene = tiny
    # a quarter of the preset's rays a step: the test is of the schedule, and a slower 2-core machine made only 17
    # steps of the full batch in its 24 s (1.5 s a step, 3.9 s with the kernel), where it needs over 20
    cfg = tiny_config("rfct-cpu", "model.kernel.start_step=15", "train.log_every=1", "train.steps=1000000",
                      f"train.rays={preset('rfct-cpu').train.rays // 4}")
    seen = []
    result = Trainer(scene, tmp_path / "run", cfg, progress=lambda *a: seen.append(a)).train(minutes=0.4, finish=False)
    # progress is the share of the budget, never going back, and names no step total (it is refitted)
    fractions = [f for stage, f, _ in seen if stage == "train"]
    assert len(fractions) > 20 and fractions == sorted(fractions) and fractions[-1] > 0.9
    assert all(" of " not in m and m.startswith("step ") for stage, _, m in seen if stage == "train")
    log = read_log(tmp_path / "run")
    # "done" when the last steps ran faster than measured and the fitted length came a little before the deadline
    # the kernel ran for several steps: the refits had a changed rate to follow
    assert result.stopped in ("time", "done") and result.step > cfg.model.kernel.start_step + 5, result.step
    # lr decays from 5e-3 to 5e-4 over the run: within a factor 1.5 of the final value at the deadline (a fit
    # from the first, kernel-free steps alone ended near 1.5e-3 with the kernel from step 30)
    assert log[-1]["lr"] < 1.5 * cfg.train.lr_final, log[-1]
    assert Config.load(tmp_path / "run" / "config.json").train.steps == pytest.approx(result.step, rel=0.1)


def test_a_field_trains_at_its_own_learning_rate(tiny, tmp_path):
    """rfct-fast's dynamic field (`lr_scale` 1/6) and the blur kernel (`kernel.lr`) have their own optimiser
    groups. Adam's first step moves each parameter by its lr times g / (|g| + eps), so the largest move in each
    module is that module's lr."""
    _, scene = tiny
    cfg = tiny_config("rfct-fast", "train.steps=1", "model.kernel.start_step=0")
    trainer = Trainer(scene, tmp_path / "fast", cfg)
    before = {n: p.detach().clone() for n, p in trainer.model.named_parameters()}
    trainer.train_step()
    moved = {n: float((p.detach() - before[n]).abs().max()) for n, p in trainer.model.named_parameters()}
    for prefix, lr in (("dynamic.", cfg.train.lr / 6), ("static.", cfg.train.lr), ("proposal.", cfg.train.lr),
                       ("kernel.", cfg.model.kernel.lr)):
        assert max(v for n, v in moved.items() if n.startswith(prefix)) == pytest.approx(lr, rel=1e-3), prefix
    # without field scales or a kernel, one group
    assert len(Trainer(scene, tmp_path / "cpu", tiny_config("nsff-cpu")).optimizer.param_groups) == 1


def test_held_out_frames_are_never_trained_on_and_are_scored(tiny, tmp_path):
    capture, scene = tiny
    cfg = tiny_config("rfct-fast", "train.steps=40", "train.holdout_min_frames=10")
    trainer = Trainer(scene, tmp_path / "run", cfg)
    assert trainer.held_out == [5]  # every 10th inner frame of 12
    gen = torch.Generator().manual_seed(0)
    assert 5 not in {trainer.data.sample(gen, 4).frame for _ in range(300)}
    result = trainer.train()
    q = json.loads((tmp_path / "run" / "run.json").read_text())["quality"]
    assert result.quality == q and q["frames"] == [5] and q["names"] == ["00005"] and q["step"] == 40
    # the score is the held-out frame's own: recompute its PSNR from a render at its camera and time, the fields'
    # own and the textured one, which never takes colour from the frame itself
    model = load_trained_model(tmp_path / "run")
    t5 = SceneMeta.field_time(model.meta.times[5])
    img = render_image(model, model.c2w[5], model.meta.intrinsics, t5)["rgb"]
    field = q["field_only"]
    assert field["psnr"] == pytest.approx(psnr(img.clamp(0, 1), trainer.data.images[5]), abs=0.05)
    assert field["psnr_moving"] is not None and field["psnr_moving"] != pytest.approx(field["psnr"], abs=1e-3)
    sources = SourceFrames(tmp_path / "run", model, exclude=[5])
    assert 5 not in sources.usable and q["textured"] is True and q["renderer"] == "rasterised"  # the shots'
    layer = sources.subject_layer  # the shot's own render: the subject drawn from frames 4 or 6, never 5
    assert layer is None or 5 not in layer.usable
    textured = render_at(model, model.c2w[5], model.meta.intrinsics, float(model.meta.times[5]), sources=sources,
                         renderer="rasterised")
    assert q["psnr"] == pytest.approx(psnr(textured.clamp(0, 1), trainer.data.images[5]), abs=0.05)
    assert q["psnr"] != pytest.approx(field["psnr"], abs=1e-3)
    with pytest.raises(ValueError, match="must not be sources"):
        score_held_out(model, trainer.data, [5], sources=SourceFrames(tmp_path / "run", model))
    # below holdout_min_frames (20 by default) every frame trains
    assert Trainer(scene, tmp_path / "all", tiny_config("rfct-fast")).held_out == []


@pytest.mark.parametrize("name", ["rfct-cpu", "rfct-fast"])
def test_resume_continues_exactly(tiny, tmp_path, name):
    _, scene = tiny
    cfg = tiny_config(name, "model.kernel.start_step=4", "model.proposal.start_step=3", "train.steps=10",
                      "train.log_every=1")
    Trainer(scene, tmp_path / "straight", cfg).train(finish=False)
    first = Trainer(scene, tmp_path / "split", cfg)
    first.progress = lambda stage, frac, msg: first.request_stop() if first.step == 5 else None
    assert first.train(finish=False).stopped == "stopped"
    resumed = Trainer(None, tmp_path / "split", resume=True)
    assert resumed.step == 5
    assert resumed.train(finish=False).step == 10
    a, b = read_log(tmp_path / "straight"), read_log(tmp_path / "split")
    assert [r["step"] for r in b] == list(range(1, 11))
    assert np.allclose([r["loss"] for r in a], [r["loss"] for r in b], rtol=1e-5, atol=1e-7)


def test_a_run_is_never_overwritten(tiny, tmp_path):
    _, scene = tiny
    Trainer(scene, tmp_path / "run", tiny_config("nsff-cpu", "train.steps=1")).train(finish=False)
    with pytest.raises(RunError, match="--resume"):
        Trainer(scene, tmp_path / "run", tiny_config())
    with pytest.raises(RunError, match="not a run"):
        Trainer(scene, tmp_path / "empty", resume=True)
    with pytest.raises(RunError, match="was trained on"):
        Trainer(tmp_path, tmp_path / "run", resume=True)


def test_a_run_resumes_on_a_copy_of_its_scene_elsewhere(tiny, tmp_path):
    """A worker on another host resumes on its own copy of the scene: the same transforms.json is the same
    scene; another scene's is refused."""
    _, scene = tiny
    Trainer(scene, tmp_path / "run", tiny_config("nsff-cpu", "train.steps=2", "train.checkpoint_every=1")).train(
        finish=False)
    copy = shutil.copytree(scene, tmp_path / "elsewhere" / "scene")
    assert Trainer(copy, tmp_path / "run", resume=True).scene_dir == copy
    t = json.loads((copy / "transforms.json").read_text())
    t["frames"] = t["frames"][:-1]
    (copy / "transforms.json").write_text(json.dumps(t))
    with pytest.raises(RunError, match="was trained on"):
        Trainer(copy, tmp_path / "run", resume=True)


def test_checkpoint_names():
    assert is_checkpoint("run/checkpoints/step_0000100.pt") and is_checkpoint("step_0000000.pt")
    assert not is_checkpoint("run/checkpoints/.step_0000100.pt.tmp") and not is_checkpoint("step_100.pt")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "bullettime.cli", *args]


def _wait_for(cond, timeout: float):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.1)
    return False


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_kill_and_resume(tiny, tmp_path, sig):
    """A training process stopped mid-way (killed, or asked to stop) resumes to the same step count, its
    loss curve continuing where it was."""
    _, scene = tiny
    run = tmp_path / "run"
    args = ["train", str(scene), "--out", str(run), "--preset", "nsff-cpu", "--steps", "60",
            "--set", "train.checkpoint_every=10", "--set", "train.log_every=5", "--set", "train.preview_every=25"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_cli(*args), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    ckpts = run / "checkpoints"
    assert _wait_for(lambda: len(list(ckpts.glob("step_*.pt"))) >= 2, 120), proc.communicate()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    stopped = sorted(int(p.stem.split("_")[1]) for p in ckpts.glob("step_*.pt"))[-1]
    assert 0 < stopped < 60
    if sig == signal.SIGTERM:
        assert proc.returncode == 143, err.decode()
        assert b"--resume" in err  # it says how to continue
    before = read_log(run)
    r = subprocess.run(_cli("train", str(scene), "--out", str(run), "--resume"), env=env, capture_output=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr.decode()
    log = read_log(run)
    steps = [row["step"] for row in log]
    assert steps == list(range(5, 61, 5))  # every logged step once: nothing lost, nothing repeated
    assert sorted(int(p.stem.split("_")[1]) for p in ckpts.glob("step_*.pt"))[-1] == 60
    # the curve continues: the first losses after the resume are far below where the run started
    after = [row["loss"] for row in log if row["step"] > stopped][:3]
    assert np.mean(after) < np.mean([row["loss"] for row in before[:2]])
    assert (run / "previews" / "latest.png").exists()


@pytest.fixture(scope="module")
def trained(tiny, tmp_path_factory) -> Path:
    """A run of the tiny scene trained for 150 steps."""
    run = tmp_path_factory.mktemp("trained") / "run"
    Trainer(tiny[1], run, tiny_config("nsff-cpu", "train.steps=150")).train()
    return run


def test_splatting_meets_the_frame_renders_at_its_ends(trained):
    """Fractional-time rendering: at r -> 0 and r -> 1 the splat reproduces the plain renders of frames n
    and n+1 (an independent path through the model: moved samples, projection, layer compositing)."""
    model = load_trained_model(trained)
    meta, intr = model.meta, model.meta.intrinsics
    n = 5
    c2w = model.c2w[n]
    for samples in (0, 48):  # the training count (32), and more samples at inference than in training
        model.cfg.render_samples = samples
        with torch.no_grad():
            plain0 = render_image(model, c2w, intr, SceneMeta.field_time(meta.times[n]))["rgb"]
            plain1 = render_image(model, c2w, intr, SceneMeta.field_time(meta.times[n + 1]))["rgb"]
            s0 = render_splatted(model, c2w, intr, n, 1e-4, "full")
            s1 = render_splatted(model, c2w, intr, n, 1 - 1e-4, "full")
            mid = render_splatted(model, c2w, intr, n, 0.5, "full")
        assert psnr(s0.clamp(0, 1), plain0.clamp(0, 1)) > 30, samples
        assert psnr(s1.clamp(0, 1), plain1.clamp(0, 1)) > 30, samples
        assert psnr(mid.clamp(0, 1), plain0.clamp(0, 1)) > 20 and not torch.allclose(mid, s0, atol=1e-4)


def test_the_subject_layer_draws_the_movers_from_their_own_frame(tiny, trained):
    """Training baked a subject layer beside the sources; at a training camera and time it draws the movers from
    that frame (their pixels there), so the render's movers are nearer the truth than the textured render's
    without it, and a view between two cameras at a time between frames still draws them."""
    from nsff_core.config import SubjectConfig
    from nsff_core.images import read_rgb
    from nsff_core.novel_views import render_view

    model = load_trained_model(trained)
    with_layer, without = SourceFrames(trained, model), SourceFrames(trained, model, subject=SubjectConfig(layer=False))
    assert with_layer.subject_layer is not None and without.subject_layer is None
    meta, n = model.meta, 5
    movers = np.load(tiny[0] / "train" / "gt" / f"{n:05d}.npz")["dynamic"]
    truth = read_rgb(tiny[1] / "images" / f"{meta.names[n]}.png") / 255.0
    cam = meta.world_cameras()[n]
    drawn = render_view(model, cam, meta.intrinsics, float(meta.times[n]), sources=with_layer)
    plain = render_view(model, cam, meta.intrinsics, float(meta.times[n]), sources=without)
    p = lambda img: -10 * np.log10(((img - truth) ** 2)[movers].mean())  # noqa: E731
    assert p(drawn) > p(plain) + 1, (p(drawn), p(plain))
    between = (meta.world_cameras()[n] + meta.world_cameras()[n + 1]) / 2
    t = float(meta.times[n] + meta.times[n + 1]) / 2
    c2w = torch.tensor(meta.normalize(between), dtype=torch.float32)
    alpha = with_layer.subject_layer.draw(c2w, meta.intrinsics, t)[1]
    assert (alpha > 0.5).sum() > 0.5 * movers.sum()


def test_textured_renders_draw_the_frames_colours(tiny, trained):
    """Training ended by writing the run's source frames; a textured render at a training camera and time is far
    nearer that frame than the fields' own, its layers are the plain render's, and fractional-time splatting meets
    it at r -> 0."""
    from nsff_core.images import read_rgb
    from nsff_core.novel_views import render_view

    model = load_trained_model(trained)
    assert sources_state(trained, model) == "ready"
    src = SourceFrames(trained, model)
    meta, n = model.meta, 5
    intr, c2w, t = meta.intrinsics, model.c2w[n], SceneMeta.field_time(meta.times[n])
    truth = torch.from_numpy(read_rgb(tiny[1] / "images" / f"{meta.names[n]}.png") / 255.0).float()
    field = torch.from_numpy(render_view(model, meta.world_cameras()[n], intr, float(meta.times[n])))
    textured = torch.from_numpy(render_view(model, meta.world_cameras()[n], intr, float(meta.times[n]), sources=src))
    assert psnr(textured, truth) > psnr(field, truth) + 1, (psnr(textured, truth), psnr(field, truth))
    rays = model.ndc_rays(c2w, torch.tensor([[10.5, 20.5], [50.5, 30.5], [90.5, 5.5]]), intr.fx, intr.fy, intr.cx,
                          intr.cy)
    plain, layered = model.render_mode(rays, t), model.render_mode(rays, t, layers=0.05)
    assert torch.allclose(layered["rgb"], plain["rgb"]) and torch.allclose(layered["depth"], plain["depth"])
    assert torch.allclose(layered["static_rgb"] + layered["dynamic_rgb"], plain["rgb"], atol=1e-6)
    # each layer's opacity is its sum of NSFF's blended weights W^s, W^d (the pair may exceed 1 by sum T a_st a_dy)
    with torch.no_grad():
        rs = model.sample_rays(rays, t, perturb=False, samples=model.render_samples)
        w_st, w_dy = vr.blended_weights(rs.alpha_static, rs.alpha_dynamic, rs.static.blend)
    assert torch.allclose(layered["static_opacity"], w_st.sum(-1), atol=1e-3)
    assert torch.allclose(layered["dynamic_opacity"], w_dy.sum(-1), atol=1e-3)
    with torch.no_grad():
        at_n = render_frame(model, c2w, intr, t, texture=ViewTexture(src, c2w, intr.height, n))["rgb"]
        s0 = render_splatted(model, c2w, intr, n, 1e-4, "full", texture=ViewTexture(src, c2w, intr.height, n, 1e-4))
    assert psnr(s0.clamp(0, 1), at_n.clamp(0, 1)) > 30


def test_the_rasterised_render_draws_what_the_ray_marched_one_does(tiny, trained):
    """The shots' default renderer, drawn from the run's baked geometry (no field queried), against the ray-marched
    textured render it stands in for: at a training camera and time it is far nearer that frame than the fields'
    own render; at the capture's held-out views (other angles, the same times) it is near the ray-marched render
    and as near the truth; render_path writes its frames."""
    from nsff_core.camera_paths import CameraPath
    from nsff_core.evaluation import read_views
    from nsff_core.images import read_rgb
    from nsff_core.novel_views import render_path, render_view

    model = load_trained_model(trained)
    src, meta, n = SourceFrames(trained, model), model.meta, 5
    cam, t = meta.world_cameras()[n], float(meta.times[n])
    truth = torch.from_numpy(read_rgb(tiny[1] / "images" / f"{meta.names[n]}.png") / 255.0).float()
    field = torch.from_numpy(render_view(model, cam, meta.intrinsics, t))
    drawn = torch.from_numpy(render_view(model, cam, meta.intrinsics, t, sources=src, renderer="rasterised"))
    print(f"at training camera {n}: rasterised {psnr(drawn, truth):.2f} dB, field-only {psnr(field, truth):.2f}")
    assert psnr(drawn, truth) > psnr(field, truth) + 3
    rows = []
    for v in read_views(tiny[0] / "held_out" / "transforms.json"):
        ref = torch.from_numpy(v["image"]).float()
        marched = torch.from_numpy(render_view(model, v["c2w"], v["intrinsics"], v["time"], sources=src))
        raster = torch.from_numpy(render_view(model, v["c2w"], v["intrinsics"], v["time"], sources=src,
                                              renderer="rasterised"))
        rows.append((psnr(raster, ref), psnr(marched, ref), psnr(raster, marched)))
    raster, marched, between = np.mean(rows, 0)
    print(f"held-out views: rasterised {raster:.2f} dB, ray-marched {marched:.2f}, between them {between:.2f}")
    assert raster > marched - 1.0 and between > 18  # 16.4, 16.1, 20.7 on this 150-step run
    intr = meta.intrinsics
    fov = np.degrees(2 * np.arctan(intr.height / 2 / intr.fy))
    path = CameraPath(intr.width, intr.height, 2, meta.world_cameras()[[2, 6]], [fov, fov], meta.times[[2, 6]])
    shot = render_path(model, path, trained.parent / "raster_shot", sources=src)
    assert len(shot.frames) == 2 and shot.video.stat().st_size > 0
    alone = render_view(model, path.c2w[1], path.intrinsics(1), float(path.times[1]), sources=src,
                        renderer="rasterised")
    assert psnr(torch.from_numpy(read_rgb(shot.frames[1]) / 255.0).float(), torch.from_numpy(alone).float()) > 40


def test_the_live_views_data_holds_the_rasterised_renders_meshes(trained):
    """Training wrote the page's live view beside the sources: each frame's block holds the very faces the
    rasterised render's static and moving meshes keep, and its depths, lifted with the frame's camera in the
    scene's own frame, land where the render's normalised points do once taken back to that frame; its subject
    box holds the subject layer's pixels at their placed depth."""
    from nsff_core.baked_render import BakedRenderer
    from nsff_core.files import read_json
    from nsff_core.live_scene import decode_frame
    from nsff_core.raster import grid_faces, merged_faces

    model = load_trained_model(trained)
    src, meta = SourceFrames(trained, model), model.meta
    renderer = BakedRenderer.of(src)
    index = read_json(trained / "sources" / "live" / "live.json")
    assert [f["name"] for f in index["frames"]] == meta.names and index["meshes"] == 4
    scale, pose = meta.normalization["scale"], np.asarray(meta.normalization["average_pose"])
    with_subject = 0
    for j in (0, 5, len(meta.names) - 1):
        f = index["frames"][j]
        block = decode_frame((trained / "sources" / "live" / f["file"]).read_bytes())
        assert len((trained / "sources" / "live" / f["file"]).read_bytes()) == f["bytes"]
        kept = {part: torch.from_numpy(block[part]) for part in ("static", "moving")}
        assert torch.equal(merged_faces(block["height"], block["width"], kept["static"]),
                           renderer._mesh(j, "static").faces), j
        assert torch.equal(grid_faces(block["height"], block["width"])[kept["moving"]],
                           renderer._mesh(j, "moving").faces), j
        c2w = np.asarray(f["c2w"]).reshape(4, 4)
        assert np.allclose(c2w, meta.world_cameras()[j], atol=1e-9)
        v, u = np.divmod(np.arange(block["width"] * block["height"]), block["width"])
        d = block["depth"].reshape(-1)
        cam = np.stack([(u + 0.5 - f["cx"]) / f["fx"] * d, -(v + 0.5 - f["cy"]) / f["fy"] * d, -d, np.ones_like(d)])
        world = (c2w @ cam)[:3].T
        mesh = renderer._mesh(j, "static").points.double().numpy()
        expected = (pose @ np.c_[mesh / scale, np.ones(len(mesh))].T)[:3].T
        used = np.unique(renderer._mesh(j, "static").faces.numpy())
        err = np.linalg.norm(world[used] - expected[used], axis=1) / np.linalg.norm(expected[used] - c2w[:3, 3], axis=1)
        assert err.max() < 2e-3, err.max()  # f16 depths: 1e-3 relative
        baked = np.load(trained / "sources" / "subject" / f"{meta.names[j]}.npz")
        alpha = baked["alpha"].astype(np.float32)
        assert (block["subject"] is not None) == (src.subject_layer is not None and bool((alpha > 0).any()))
        if block["subject"] is not None:
            with_subject += 1
            x0, y0, w, h = block["subject"]["box"]
            assert (alpha[y0:y0 + h, x0:x0 + w] > 0).sum() == (alpha > 0).sum()  # the box holds all of it
            on = alpha[y0:y0 + h, x0:x0 + w] > 0
            assert np.allclose(block["subject"]["depth"][on], baked["depth"][y0:y0 + h, x0:x0 + w][on] / scale,
                               rtol=2e-3)
    print(f"frames with a subject in the live view: {with_subject} of 3")


def test_render_modes(trained):
    from nsff_core.novel_views import render_view

    model = load_trained_model(trained)
    meta = model.meta
    c2w, t = meta.world_cameras()[4], float(meta.times[4])
    with torch.no_grad():
        plain = render_image(model, model.c2w[4], meta.intrinsics, SceneMeta.field_time(t))
    imgs = {m: render_view(model, c2w, meta.intrinsics, t, m) for m in ("full", "static", "dynamic", "depth")}
    for m, img in imgs.items():
        assert img.shape == (54, 96, 3) and img.min() >= 0 and img.max() <= 1, m
    assert np.allclose(imgs["full"], plain["rgb"].clamp(0, 1).numpy(), atol=1e-5)
    assert np.allclose(imgs["static"], plain["rgb_static"].clamp(0, 1).numpy(), atol=1e-5)
    assert np.allclose(imgs["depth"][..., 0], 1 - plain["depth"].numpy(), atol=1e-5)
    assert not np.allclose(imgs["static"], imgs["dynamic"], atol=1e-3)
    # between frames every mode goes through the splatting path
    mid = 0.5 * (meta.times[4] + meta.times[5])
    for m in ("full", "dynamic", "depth"):
        img = render_view(model, c2w, meta.intrinsics, float(mid), m)
        assert img.shape == (54, 96, 3) and np.isfinite(img).all()
    with pytest.raises(ValueError, match="choose one of"):
        render_view(model, c2w, meta.intrinsics, t, "xray")


def test_cli_render_and_eval(tiny, tmp_path):
    capture, scene = tiny
    run = tmp_path / "run"
    r = subprocess.run(_cli("train", str(scene), "--out", str(run), "--preset", "nsff-cpu", "--steps", "20"),
                       capture_output=True, timeout=300)
    assert r.returncode == 0, r.stderr.decode()
    # a slow-motion preset path: fractional times go through the splatting renderer
    out = tmp_path / "shot"
    r = subprocess.run(_cli("render", str(run), "--preset", "slowmo", "--frames", "5", "--time", "0.4",
                            "--time-end", "0.6", "--out", str(out)), capture_output=True, timeout=300)
    assert r.returncode == 0, r.stderr.decode()
    assert len(list((out / "frames").glob("*.png"))) == 5
    path = json.loads((out / "camera_path.json").read_text())
    assert len(path["camera_path"]) == 5 and path["camera_path"][0]["render_time"] == pytest.approx(0.4)
    import cv2
    cap = cv2.VideoCapture(str(out / "video.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (96, 54)
    # the same path JSON, edited by a studio, renders again; an existing output folder is refused
    r = subprocess.run(_cli("render", str(run), "--path", str(out / "camera_path.json"), "--out", str(out)),
                       capture_output=True, timeout=300)
    assert r.returncode == 2 and b"not empty" in r.stderr
    metrics = tmp_path / "metrics.json"
    r = subprocess.run(_cli("eval", str(run), "--views", str(capture / "held_out" / "transforms.json"),
                            "--out", str(metrics)), capture_output=True, timeout=300)
    assert r.returncode == 0, r.stderr.decode()
    m = json.loads(metrics.read_text())
    assert len(m["views"]) == 6 and np.isfinite(m["mean"]["psnr"]) and 0 < m["mean"]["ssim"] <= 1
    assert m["mean"]["lpips"] == "unavailable" or 0 <= m["mean"]["lpips"] <= 1
    # a render-time sample count: the same run scored with 4 samples a ray instead of its 32 gives other figures
    quick = tmp_path / "quick.json"
    r = subprocess.run(_cli("eval", str(run), "--views", str(capture / "held_out" / "transforms.json"),
                            "--out", str(quick), "--samples", "4"), capture_output=True, timeout=300)
    assert r.returncode == 0, r.stderr.decode()
    assert json.loads(quick.read_text())["mean"]["psnr"] != pytest.approx(m["mean"]["psnr"], abs=1e-3)
    r = subprocess.run(_cli("render", str(run), "--preset", "bullet", "--out", str(tmp_path / "bad"), "--samples",
                            "2"), capture_output=True, timeout=300)
    assert r.returncode == 2 and b"4 to 256" in r.stderr


def test_scene_cameras_round_trip_to_the_world_frame(tiny):
    capture, scene = tiny
    from nsff_core.files import read_json
    from nsff_core.scene_data import SceneData

    meta = SceneData(scene).meta
    given = np.array([f["transform_matrix"] for f in read_json(scene / "transforms.json")["frames"]])
    assert np.allclose(meta.world_cameras(), given, atol=1e-9)
    assert np.allclose(meta.normalize(given), meta.c2w, atol=1e-9)


def test_mixed_precision_step(tiny, tmp_path):
    """bf16 autocast (forced: "auto" is float32 on a CPU without bf16 in hardware) trains: the MLPs compute in
    bf16, the losses are finite, the weights stay float32."""
    _, scene = tiny
    tr = Trainer(scene, tmp_path / "run", tiny_config("rfct-cpu", "train.amp=bf16", "model.kernel.start_step=0"))
    seen = []
    hook = tr.model.static.register_forward_hook(lambda mod, inp, out: seen.append(out.sigma.dtype))
    rows = [tr.train_step() for _ in range(3)]
    hook.remove()
    assert tr.model.amp and torch.bfloat16 in seen
    assert all(np.isfinite(r["loss"]) for r in rows)
    assert all(p.dtype == torch.float32 for p in tr.model.parameters())


@pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None,
                    reason="torch.compile on the CPU needs a C++ compiler (g++, or $CXX); install build-essential")
def test_compiled_fields_train_as_the_eager_ones(tiny, tmp_path):
    """`train.compile` (torch.compile of the fields) gives the eager run's losses, and its checkpoint loads
    into an eager model. Float32 and no density noise: the compiled kernels' own RNG and bf16 rounding differ."""
    _, scene = tiny
    cfg = tiny_config("rfct-fast", "train.amp=off", "model.sigma_noise=0", "model.kernel.start_step=0",
                      "model.proposal.start_step=2", "train.steps=4", "train.log_every=1")
    Trainer(scene, tmp_path / "eager", cfg).train(finish=False)
    compiled = Trainer(scene, tmp_path / "compiled", apply_overrides(cfg, ["train.compile=true"]))
    assert all(f._compiled_call_impl is not None
               for f in (compiled.model.static, compiled.model.dynamic, compiled.model.proposal))
    compiled.train(finish=False)
    a, b = read_log(tmp_path / "eager"), read_log(tmp_path / "compiled")
    assert [r["step"] for r in b] == [1, 2, 3, 4]
    assert np.allclose([r["loss"] for r in a], [r["loss"] for r in b], rtol=1e-4, atol=1e-6)
    model = load_trained_model(tmp_path / "compiled", torch.device("cpu"))
    assert model.step == 4 and model.static._compiled_call_impl is None


class MovingBox(torch.nn.Module):
    """An analytic dynamic field with a known scene flow: a textured box sliding along NDC x at speed v
    (per unit of field time). The warped render from either neighbour must reproduce the reference ray."""

    def __init__(self, v: float, dt: float, flow_scale: float = 1.0):
        super().__init__()
        self.v, self.dt, self.flow_scale = v, dt, flow_scale

    def forward(self, x, t, d=None, noise_std=0.0):
        from nsff_core.fields import DynamicOutput
        rel = x[..., 0] - self.v * t
        inside = (rel.abs() < 0.3) & (x[..., 2] > -0.2) & (x[..., 2] < 0.4)
        rgb = torch.stack([torch.sigmoid(8 * rel), torch.sigmoid(-8 * rel), torch.full_like(rel, 0.5)], -1)
        f = torch.zeros_like(x)
        f[..., 0] = self.v * self.dt * self.flow_scale
        zero = torch.zeros_like(rel)
        return DynamicOutput(rgb, inside.float() * 30.0, f, -f, zero, zero)


def test_warped_render_with_a_known_flow(tiny):
    from nsff_core.model import NSFFModel
    from nsff_core.scene_data import SceneData

    _, scene = tiny
    data = SceneData(scene)
    model = NSFFModel(preset("nsff-cpu").model, data.meta)
    dt = float(model.field_times[6] - model.field_times[5])
    H, W = data.images.shape[1:3]
    batch = data.batch_at(5, torch.arange(H * W))
    model.dynamic = MovingBox(v=0.6, dt=dt)
    with torch.no_grad():
        out = model.training_pass(batch, step=0)
    # rays that see the box (p = 0: W_{j->i} is the ray's dynamic opacity)
    hit = vr.disocclusion_weight(out["warped_weights"], out["disocc"])[1] > 0.5
    assert hit.float().mean() > 0.05
    for j in (0, 1):  # warped from i-1 and from i+1
        assert torch.allclose(out["warped"][j], out["rgb_dynamic"], atol=1e-5)
    assert torch.allclose(out["flow_ij"] + out["flow_ji"], torch.zeros(()), atol=1e-7)  # the cycle closes
    # with a wrong flow (half the true one) the warp no longer explains the rays that see the box
    model.dynamic = MovingBox(v=0.6, dt=dt, flow_scale=0.5)
    with torch.no_grad():
        wrong = model.training_pass(batch, step=0)
    assert (wrong["warped"][1][hit] - wrong["rgb_dynamic"][hit]).abs().max() > 0.05


def test_the_ablation_switches_route_each_term(tiny):
    """Issue 19's ablation keeps the dynamic path's earlier forms behind loss switches: each one changes its own
    term, and only that one, to the form it names (the loss functions have their own hand-worked tests)."""
    from dataclasses import replace

    from nsff_core.model import NSFFModel
    from nsff_core.objective import total_loss
    from nsff_core.scene_data import SceneData

    data = SceneData(tiny[1])
    cfg = resolve_schedule(tiny_config("rfct-fast", "model.kernel.start_step=0"), data.n_frames)
    torch.manual_seed(0)
    model = NSFFModel(cfg.model, data.meta)
    H, W = data.images.shape[1:3]
    batch = data.batch_at(5, torch.arange(0, H * W, 5))
    with torch.no_grad():
        out = model.training_pass(batch, step=0)
    target, nb = batch.rgb, batch.neighbour_valid[:, None].expand(2, len(batch.rgb))

    def terms(**switch):
        return total_loss(out, batch, replace(cfg.loss, **switch), step=0)[1]

    base = terms()
    assert base["pho_dynamic"] == pytest.approx(L.dynamic_color_loss(out["rgb_dynamic_blur"], target).item())
    W_warped = (out["warped_weights"] * (1 - out["disocc"])).sum(-1)  # NSFF's compute_2d_prob
    assert base["pho"] == pytest.approx(L.photometric_consistency_loss(out["warped"], target, W_warped, nb).item())

    sharp = terms(blurred_terms="color")  # only L_cb through the kernel
    assert sharp["cb"] == base["cb"]
    assert sharp["pho_dynamic"] == pytest.approx(L.dynamic_color_loss(out["rgb_dynamic"], target).item())
    moving = batch.moving
    assert sharp["static"] == pytest.approx(L.static_color_loss(out["rgb_static"], target, moving).item())
    assert sharp["static"] != pytest.approx(base["static"].item())

    ref = terms(pho_weights="reference")  # W from the reference ray's dynamic-only weights
    W_ref = (out["w_dynamic_only"][None] * (1 - out["disocc"])).sum(-1)
    assert ref["pho"] == pytest.approx(L.photometric_consistency_loss(out["warped"], target, W_ref, nb).item())
    assert ref["pho"] != pytest.approx(base["pho"].item())

    mean = terms(pho_neighbours="mean")  # one weighted mean over both neighbours, not their sum
    err = ((out["warped"] - target[None]) ** 2).mean(-1)
    assert mean["pho"] == pytest.approx(((err * W_warped * nb).sum() / (W_warped * nb).sum()).item())

    by_count = terms(ds_window_unit="samples")  # 12/128 of 8 samples: one sample either side
    S = out["s"].shape[-1]
    WD = L.window_sum(out["w_dynamic"], torch.arange(S, dtype=torch.float32).expand_as(out["s"]), 1.0)
    ce = (-(WD * torch.log(1 - out["w_static"] + 1e-6)).sum(-1)).mean()
    assert by_count["ds"] == pytest.approx(cfg.loss.ds * ce.item())
    for switched in (sharp, ref, mean, by_count):  # each switch leaves the other terms as they were
        changed = {k for k in base if switched[k] != base[k]}
        assert len(changed) <= 2 and changed <= {"pho_dynamic", "static", "pho", "ds"}
    with pytest.raises(ValueError, match="loss.pho_weights='warpd': choose one of warped, reference"):
        terms(pho_weights="warpd")


def test_the_canonical_tie_moves_the_deformation_and_leaves_the_flows_to_the_data(tiny):
    """A deformed dynamic field: L_canonical's gradient reaches the motion MLP's offset outputs, never its scene
    flow outputs (pulled towards a deformation that has not learnt the motion, the flows collapsed to it)."""
    from nsff_core import losses as L
    from nsff_core.model import NSFFModel
    from nsff_core.scene_data import SceneData

    _, scene = tiny
    data = SceneData(scene)
    cfg = resolve_schedule(apply_overrides(preset("rfct-fast"), [
        "model.dynamic.encoding=deform", "model.dynamic.deform.activation=silu"]), len(data.meta.names))
    torch.manual_seed(0)
    model = NSFFModel(cfg.model, data.meta)
    out = model.training_pass(data.batch_at(5, torch.arange(0, 96 * 54, 7)), step=0)
    canon = L.canonical_consistency_loss(out["canonical"], out["canonical_warped"], out["w_dynamic_only"],
                                         out["disocc"], torch.ones(2, out["canonical"].shape[0]))
    assert canon.item() > 0
    canon.backward()
    g = model.dynamic.motion_out.weight.grad
    assert g[0:3].abs().sum() > 0  # the offset to the canonical space learns from it
    assert g[3:9].abs().sum() == 0  # the flows do not
    # the same point queried through the field and through canonical_of lands at one canonical point
    x, t = torch.rand(4, 3, 3) * 2 - 1, torch.full((4, 3), 0.25)
    assert torch.allclose(model.dynamic(x, t).canonical, model.dynamic.canonical_of(x, t))


@pytest.mark.parametrize("name, overrides", [("nsff-cpu", []), ("rfct-fast", ["model.proposal.start_step=0"]),
                                             ("rfct-fast", ["model.proposal.bins=0"])])  # a proposal, or not
def test_early_ray_termination_matches_the_full_render(tiny, name, overrides):
    """render_mode (pieces, early termination) against render_rays (every sample): the same image to within
    its threshold, both as initialised (faint fields) and with 60 added to every density (opaque fields), where
    most samples are never evaluated."""
    import dataclasses

    from nsff_core.model import NSFFModel
    from nsff_core.scene_data import SceneData

    _, scene = tiny
    data = SceneData(scene)
    cfg = resolve_schedule(apply_overrides(preset(name), overrides), len(data.meta.names)).model
    torch.manual_seed(0)
    model = NSFFModel(cfg, data.meta).eval()
    H, W = data.images.shape[1:3]
    intr = data.meta.intrinsics
    uv = torch.stack(torch.meshgrid(torch.arange(W), torch.arange(H), indexing="xy"), -1).reshape(-1, 2) + 0.5
    rays = model.ndc_rays(model.c2w[3], uv.float(), intr.fx, intr.fy, intr.cx, intr.cy)
    t = float(model.field_times[3])
    seen = {"points": 0, "extra": 0.0}

    def counted(forward):
        def run(x, *args):
            seen["points"] += x.shape[0] * x.shape[1]
            out = forward(x, *args)
            return dataclasses.replace(out, sigma=out.sigma + seen["extra"])
        return run

    model.static.forward, model.dynamic.forward = counted(model.static.forward), counted(model.dynamic.forward)
    every = rays.origins.shape[0] * model.render_samples
    with torch.no_grad():
        for extra in (0.0, 60.0):
            seen["extra"], seen["points"] = extra, 0
            want = model.render_rays(rays, t)
            assert seen["points"] == 2 * every  # at the inference sample count, not the training one
            for mode, key in [("full", "rgb"), ("static", "rgb_static"), ("dynamic", "rgb_dynamic")]:
                seen["points"] = 0
                got = model.render_mode(rays, t, mode)
                assert (got["rgb"] - want[key]).abs().max() < 2e-4, (mode, extra)
                assert seen["points"] <= (2 if mode == "full" else 1) * every  # only the fields it shows
                if mode == "full":
                    assert (got["depth"] - want["depth"]).abs().max() < 2e-4
                    full_points = seen["points"]
            if extra:  # opaque after about 6 samples: the pieces of 4 and 4 are evaluated, nothing after
                assert full_points == 2 * min(8, model.render_samples) * rays.origins.shape[0], \
                    "samples past 8 were evaluated"


def test_training_with_the_proposal_sampler(tiny, tmp_path):
    """model.proposal: after a warm-up the samples are drawn from the proposal field's histogram, so they
    gather (no longer even), the kernel's rays share their pixel's samples, and the splatting path still
    meets the plain render at a frame's time (depth layers, not sample indices)."""
    _, scene = tiny
    cfg = tiny_config("rfct-fast", "model.proposal.start_step=50", "model.kernel.start_step=20",
                      "train.steps=200", "train.log_every=1")
    Trainer(scene, tmp_path / "run", cfg).train(finish=False)
    log = read_log(tmp_path / "run")
    assert all(np.isfinite(r["proposal"]) and np.isfinite(r["loss"]) for r in log) and "ali" in log[-1]
    model = load_trained_model(tmp_path / "run")
    meta, intr = model.meta, model.meta.intrinsics
    n, c2w = 5, model.c2w[5]
    uv = torch.stack(torch.meshgrid(torch.arange(0, 96, 3), torch.arange(0, 54, 3), indexing="xy"), -1)
    rays = model.ndc_rays(c2w, uv.reshape(-1, 2).float() + 0.5, intr.fx, intr.fy, intr.cx, intr.cy)
    with torch.no_grad():
        s, _ = model.ray_depths(rays, float(model.field_times[n]), 8, perturb=False)
        plain = render_image(model, c2w, intr, SceneMeta.field_time(meta.times[n]))["rgb"]
        splat = render_splatted(model, c2w, intr, n, 1e-4, "full")
    assert (s[:, 1:] >= s[:, :-1]).all() and (s.diff(dim=-1).std(-1) > 1e-3).float().mean() > 0.9
    assert psnr(splat.clamp(0, 1), plain.clamp(0, 1)) > 30
    model.step = 49  # weights from before the warm-up ended render as they were trained: on even samples
    s, _ = model.ray_depths(rays, float(model.field_times[n]), 8, perturb=False)
    assert torch.allclose(s, (torch.arange(8) + 0.5).expand_as(s) / 8)


class _ConstantFlowField(torch.nn.Module):
    """A dynamic field whose scene flow is the same everywhere: +0.01 NDC in x a frame forward, -0.02 backward."""

    def forward(self, x, t, d=None, noise_std=0.0):
        from nsff_core.fields import DynamicOutput
        one = torch.ones_like(x[..., 0])
        step = lambda v: torch.stack([v * one, 0 * one, 0 * one], -1)  # noqa: E731
        return DynamicOutput(0.5 * torch.ones_like(x), one, step(0.01), step(-0.02), one, one)


def test_the_chained_track_carries_the_point_frame_by_frame_and_projects_it_where_it_got_to(tiny):
    """NSFFModel._chain_pixels against the track worked out by hand: with a constant scene flow the point of frame
    i is at X + k f after k frames, projected by frame i -+ k's camera; the multi-frame L_geo is logged and its
    gradient reaches the real field's flow outputs."""
    from nsff_core import losses as L
    from nsff_core.model import NSFFModel
    from nsff_core.objective import total_loss
    from nsff_core.rays import ndc_to_world, project
    from nsff_core.scene_data import SceneData

    _, scene = tiny
    data = SceneData(scene, chain_frames=3)
    cfg = resolve_schedule(apply_overrides(preset("rfct-fast"), ["loss.flow_chain=0.02", "loss.chain_frames=3"]),
                           len(data.meta.names))
    torch.manual_seed(0)
    model = NSFFModel(cfg.model, data.meta)
    field, model.dynamic = model.dynamic, _ConstantFlowField()
    X = torch.tensor([[0.1, -0.2, 0.3], [-0.3, 0.1, 0.6]])
    px = model._chain_pixels(5, X, torch.zeros(2, 3), 0.0, 3)
    assert px.shape == (2, 2, 2, 2)
    cam = data.meta.frame_intrinsics
    for d, (step, f) in enumerate(((-1, -0.02), (1, 0.01))):
        for k in (2, 3):
            j = 5 + step * k
            want = project(ndc_to_world(X + torch.tensor([k * f, 0.0, 0.0]), data.meta.ndc), model.c2w[j],
                           cam[j].fx, cam[j].fy, cam[j].cx, cam[j].cy)[0]
            assert torch.allclose(px[d, k - 2], want, atol=1e-4)

    model.dynamic = field
    batch = data.batch_at(5, torch.arange(0, 96 * 54, 7))
    assert batch.chain_flow.shape == (2, 2, len(batch.uv), 2) and batch.chain_valid.any()
    out = model.training_pass(batch, step=0)
    assert total_loss(out, batch, cfg.loss, step=0)[1]["geo_chain"].item() > 0
    on = out["chain_rays"]
    assert torch.equal(on, torch.nonzero(batch.moving).squeeze(1)) and len(on) > 0  # the movers' rays only
    L.flow_loss(out["chain_pixels"].flatten(0, 1), batch.uv[on], batch.chain_flow[:, :, on].flatten(0, 1),
                batch.chain_valid[:, :, on].flatten(0, 1)).backward()
    assert model.dynamic.sigma_extra.weight.grad[1:7].abs().sum() > 0  # the scene flow outputs learn from it
