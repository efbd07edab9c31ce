"""The local model store of monocular depth models: a tiny randomly initialised Depth Anything V2 of the real
architecture (transformers' config classes) saved to a folder goes through the real loading, resizing, inference
and alignment, and through `prepare` offline; the robust alignment against hand numbers; what the store says
when it is empty or a folder is not a depth model."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nsff_core.files import read_json
from nsff_core.prepare import depth_models
from nsff_core.prepare.depth import monocular_depth, robust_scale_shift
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.options import FrameSelection
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.synthetic import SyntheticConfig, generate

TINY = SyntheticConfig(width=96, height=54, frames=10, held_out_every=5, orbit_frames=2, blur_subframes=0,
                       clip=False, texture_detail=0.35)


def tiny_depth_anything(folder, seed: int = 0):
    """A Depth Anything V2 (DINOv2 backbone + DPT head) of a few thousand parameters, random weights with a head
    whose output varies over the image, saved as a Hugging Face folder: config.json, model.safetensors,
    preprocessor_config.json (the processor of the published models: keep the aspect, multiples of 14)."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    torch.manual_seed(seed)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            patch_size=14, image_size=56, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, patch_size=14,
                              neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16, head_hidden_size=8,
                              depth_estimation_type="relative")
    model = DepthAnythingForDepthEstimation(cfg).eval()
    with torch.no_grad():
        model.head.conv3.bias.fill_(0.5)  # a positive disparity everywhere, varying with the image
    model.save_pretrained(folder)
    DPTImageProcessor(do_resize=True, size={"height": 56, "width": 56}, keep_aspect_ratio=True, ensure_multiple_of=14,
                      resize_method="lower_bound", do_normalize=True, image_mean=[0.485, 0.456, 0.406],
                      image_std=[0.229, 0.224, 0.225]).save_pretrained(folder)
    return folder


def test_robust_alignment_ignores_outliers():
    pred = np.arange(10, dtype=np.float64)
    target = 2 * pred + 1
    target[[2, 7]] = [100.0, -50.0]  # two mismatched points
    s, b = robust_scale_shift(pred, target)
    assert s == pytest.approx(2.0) and b == pytest.approx(1.0)


def test_an_empty_store_says_so_and_how_to_add_a_model(tmp_path, monkeypatch):
    monkeypatch.setenv(depth_models.MODELS_ENV, str(tmp_path / "store"))
    assert depth_models.store_dir() == tmp_path / "store"
    assert depth_models.installed() == [] and depth_models.best_installed() is None
    text = depth_models.listing()
    assert "no depth model is installed" in text
    assert f'hf download depth-anything/Depth-Anything-V2-Small-hf --local-dir "{tmp_path / "store"}' in text
    assert "Apache-2.0 (commercial use allowed)" in text and text.count("NON-COMMERCIAL") == 2
    with pytest.raises(PrepareError, match="no depth model 'depth-anything-v2-small'") as e:
        depth_models.resolve("depth-anything-v2-small")
    assert "hf download depth-anything/Depth-Anything-V2-Small-hf" in e.value.hint and "Apache-2.0" in e.value.hint


def test_a_folder_that_is_not_a_depth_model_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(PrepareError, match="has no config.json"):
        depth_models.resolve(str(tmp_path / "empty"))
    (tmp_path / "bert").mkdir()
    (tmp_path / "bert" / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(PrepareError, match="holds a 'bert' model, not a depth estimator"):
        depth_models.resolve(str(tmp_path / "bert"))


def test_a_tiny_depth_anything_loads_from_the_store_runs_and_is_aligned(tmp_path, monkeypatch):
    store = tmp_path / "store"
    tiny_depth_anything(store / "depth-anything-v2-small")
    (store / "notes").mkdir()  # not a model: not listed
    monkeypatch.setenv(depth_models.MODELS_ENV, str(store))
    found = depth_models.installed()
    assert [(m.name, m.kind) for m in found] == [("depth-anything-v2-small", "huggingface")]
    assert depth_models.best_installed() == found[0] == depth_models.resolve("depth-anything-v2-small")
    model = depth_models.load(found[0])
    assert model.name == "depth_anything:depth-anything-v2-small"
    img = (np.random.default_rng(0).random((54, 96, 3)) * 255).astype(np.uint8)
    disp = model.disparity(img)  # resized to multiples of 14 for the network, back to the frame after
    assert disp.shape == (54, 96) and np.isfinite(disp).all() and disp.std() > 0
    # static points whose true disparity is 3 x the model's + 0.2, two of them mismatched: the frame's prior
    # is the model's map in that scale and shift
    uv = np.array([[u + 0.5, v + 0.5] for u in range(2, 96, 9) for v in range(3, 54, 10)])
    true = 3 * disp[uv[:, 1].astype(int), uv[:, 0].astype(int)] + 0.2
    z = 1 / true
    z[[0, 5]] *= 4
    depth = monocular_depth(model, img, uv, z)
    np.testing.assert_allclose(1 / depth, 3 * disp + 0.2, rtol=1e-4)


def test_prepare_takes_the_stores_model_offline_and_names_it(tmp_path, monkeypatch):
    capture = tmp_path / "capture"
    generate(capture, TINY)
    folder = tiny_depth_anything(tmp_path / "models" / "my-depth")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    opts = PrepareOptions(selection=FrameSelection(height=None), depth_model=str(folder))
    report = prepare(capture / "train", tmp_path / "scene", opts)
    saved = read_json(tmp_path / "scene" / "report.json")
    assert saved["depth_prior"]["source"] == report["depth_prior"]["source"] == "depth_anything:my-depth"
    assert saved["depth_prior"]["model_path"] == str(folder) and saved["depth_prior"]["seconds"] > 0
    assert saved["depth_prior"]["inside_motion_masks"] == "learned prior"
    tf = read_json(tmp_path / "scene" / "transforms.json")
    assert tf["depth_prior"] == "depth_anything:my-depth"
    depth = np.load(tmp_path / "scene" / tf["frames"][3]["depth_file_path"])
    assert np.isfinite(depth).all() and (depth > 0).all()  # the movers keep the model's depth

    # "auto" (the default) takes the store's best; a broken one there leaves the SfM points and says so
    store = tmp_path / "store"
    (store / "depth-anything-v2-base").mkdir(parents=True)
    (store / "depth-anything-v2-base" / "config.json").write_text(json.dumps({"model_type": "depth_anything"}))
    monkeypatch.setenv(depth_models.MODELS_ENV, str(store))
    report = prepare(capture / "train", tmp_path / "scene2", PrepareOptions(selection=FrameSelection(height=None)))
    assert report["depth_prior"]["source"] == "triangulated-flow"
    assert any("depth-anything-v2-base in the model store could not be loaded" in w for w in report["warnings"])
    with pytest.raises(PrepareError, match="cannot be loaded as a depth model"):
        prepare(capture / "train", tmp_path / "scene3", PrepareOptions(selection=FrameSelection(height=None),
                                                                      depth_model="depth-anything-v2-base"))


def test_the_command_line_prepares_a_clip_with_a_model_folder_offline(tmp_path, small_clip):
    """`bullettime prepare CLIP --out D --depth-model FOLDER`, a real subprocess on a real clip, with the hub
    pointed at a closed port: any download attempt would fail the run."""
    import os
    import subprocess
    import sys

    folder = tiny_depth_anything(tmp_path / "da-tiny")
    env = {**os.environ, "HF_ENDPOINT": "http://127.0.0.1:9", "HF_HUB_OFFLINE": "1"}
    r = subprocess.run([sys.executable, "-m", "bullettime.cli", "prepare", str(small_clip), "--out",
                        str(tmp_path / "scene"), "--depth-model", str(folder)], capture_output=True, text=True,
                       env=env)
    assert r.returncode == 0, r.stderr
    report = read_json(tmp_path / "scene" / "report.json")
    assert report["depth_prior"]["source"] == "depth_anything:da-tiny"
    assert report["depth_prior"]["model_path"] == str(folder)
    assert "da-tiny" in r.stdout  # the summary names the prior too


def test_the_movers_weight_is_pulled_to_a_learned_prior_only(tmp_path):
    """rfct-fast's L_z spread term acts on the motion-mask rays where the prior has a depth: with a model's prior
    it is in the loss; with the classical prior (no depth inside the masks) it never is, so nothing changes for a
    scene prepared without a model."""
    from nsff_core.config import apply_overrides, preset
    from nsff_core.trainer import Trainer, read_log

    capture = tmp_path / "capture"
    generate(capture, TINY)
    folder = tiny_depth_anything(tmp_path / "models" / "tiny")
    cfg = apply_overrides(preset("rfct-fast"), ["train.preview_every=1000000000", "train.log_every=1",
                                                "train.steps=12", "train.checkpoint_every=12"])
    assert cfg.loss.depth_spread > 0
    seen = {}
    for name, model in (("learned", str(folder)), ("classical", "none")):
        prepare(capture / "train", tmp_path / name, PrepareOptions(selection=FrameSelection(height=None),
                                                                   depth_model=model))
        Trainer(tmp_path / name, tmp_path / f"run_{name}", cfg).train(finish=False)  # only its log is read
        seen[name] = [row.get("z_spread") for row in read_log(tmp_path / f"run_{name}")]
    assert any(v is not None and v > 0 for v in seen["learned"]), seen
    assert all(v is None for v in seen["classical"]), seen
