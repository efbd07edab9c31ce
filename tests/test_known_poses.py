"""Captures with known cameras: poses written equal poses given; the flow-triangulated depth prior."""

import numpy as np

from nsff_core.files import read_json
from nsff_core.prepare.options import FrameSelection
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.prepare.quality import against_synthetic
from tests.conftest import shared_data


def test_transforms_json_round_trip(synthetic, tmp_path):
    src = read_json(synthetic / "train" / "transforms.json")
    report = prepare(synthetic / "train", tmp_path / "scene", PrepareOptions())
    out = read_json(tmp_path / "scene" / "transforms.json")
    assert report["poses"]["source"] == "transforms.json"
    assert len(out["frames"]) == len(src["frames"])
    for a, b in zip(out["frames"], src["frames"]):
        np.testing.assert_array_equal(np.array(a["transform_matrix"]), np.array(b["transform_matrix"]))
        assert a["time"] == b["time"]
    assert out["fl_x"] == src["fl_x"] and out["cx"] == src["cx"]
    # triangulated with the true poses: a depth prior and masks as good as or better than SfM's
    q = against_synthetic(tmp_path / "scene", synthetic)
    print("known-pose figures:", q)
    # the matrices are equal: what is left is the alignment's arithmetic, a few ulps of a rotation (~1e-14 deg)
    assert q["rotation_deg_max"] < 1e-9 and q["centre_rel_max"] < 1e-9
    assert q["depth_disparity_corr"] > 0.5 and q["mask_iou"] > 0.4
    assert report["depth_prior"]["source"] == "triangulated-flow"
    # made from static points, the classical prior has no depth for what moves: none inside the motion masks
    from nsff_core.images import read_mask
    for f in out["frames"][::5]:
        depth, moving = np.load(tmp_path / "scene" / f["depth_file_path"]), read_mask(tmp_path / "scene" / f["mask_path"])
        assert moving.any() and np.isnan(depth[moving]).all() and np.isfinite(depth[~moving]).all()
    assert report["depth_prior"]["inside_motion_masks"] == "none (static points only)"
    assert any("how far away the moving subject is" in w for w in report["warnings"]), report["warnings"]


def test_transforms_json_resized_scales_intrinsics(synthetic, tmp_path):
    report = prepare(synthetic / "train", tmp_path / "s", PrepareOptions(selection=FrameSelection(height=72)))
    out = read_json(tmp_path / "s" / "transforms.json")
    src = read_json(synthetic / "train" / "transforms.json")
    assert (out["w"], out["h"]) == (128, 72)
    assert abs(out["fl_x"] - src["fl_x"] / 2) < 1e-9 and abs(out["cx"] - src["cx"] / 2) < 1e-9
    np.testing.assert_array_equal(out["frames"][5]["transform_matrix"], src["frames"][5]["transform_matrix"])
    assert report["scene"]["width"] == 128


def _llff_reference(pb: np.ndarray) -> np.ndarray:
    """Independent conversion, as the LLFF loader does: [down, right, back] -> [right, up, back]."""
    poses = pb[:, :15].reshape(-1, 3, 5).transpose(1, 2, 0)
    poses = np.concatenate([poses[:, 1:2], -poses[:, 0:1], poses[:, 2:]], 1)
    c2w = np.tile(np.eye(4), (pb.shape[0], 1, 1))
    c2w[:, :3, :4] = poses[:, :4].transpose(2, 0, 1)
    return c2w


def test_llff_round_trip(tmp_path):
    fern = shared_data("fern_llff")
    report = prepare(fern, tmp_path / "scene", PrepareOptions())
    out = read_json(tmp_path / "scene" / "transforms.json")
    pb = np.load(fern / "poses_bounds.npy")
    ref = _llff_reference(pb)
    got = np.array([f["transform_matrix"] for f in out["frames"]])
    np.testing.assert_allclose(got, ref, atol=1e-12)
    # full-resolution focal 3260.5 px (README) scaled to the working width
    # each row holds a 3x5 matrix row-major: full-resolution h, w, f are entries 4, 9, 14
    assert abs(out["fl_x"] - pb[0, 14] * out["w"] / pb[0, 9]) < 1e-6
    assert [f["near"] for f in out["frames"]] == list(pb[:, 15])
    assert report["poses"]["source"] == "llff"


def test_a_frame_outside_the_capture_folder_is_refused(tmp_path):
    import json

    import pytest

    from nsff_core.images import write_rgb
    from nsff_core.prepare.errors import PrepareError
    from nsff_core.prepare.known_poses import read_transforms

    write_rgb(tmp_path / "secret.png", np.zeros((8, 8, 3), np.float32))  # exists, but not in the capture
    cap = tmp_path / "capture"
    cap.mkdir()
    eye = np.eye(4).tolist()
    (cap / "transforms.json").write_text(json.dumps({"fl_x": 8, "frames": [
        {"file_path": "../secret.png", "transform_matrix": eye}]}))
    with pytest.raises(PrepareError, match="outside the capture folder") as e:
        read_transforms(cap)
    assert e.value.code == "transforms_mismatch"
