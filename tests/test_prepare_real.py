"""`prepare` on real data from ../shared/data: LLFF fern photos (reference poses) and two real clips."""
import numpy as np
import pytest

from nsff_core.files import read_json
from nsff_core.pose_eval import pose_errors
from nsff_core.prepare.frames import FrameSelection
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.prepare.quality import scene_poses
from tests.conftest import shared_data
from tests.test_known_poses import _llff_reference


def test_fern_estimated_poses_match_reference(tmp_path):
    images = shared_data("fern_llff/images_8")
    report = prepare(images, tmp_path / "fern", PrepareOptions())
    est, frames = scene_poses(tmp_path / "fern")
    ref = _llff_reference(np.load(images.parent / "poses_bounds.npy"))[[f["frame_index"] for f in frames]]
    err = pose_errors(est, ref)
    print("fern pose errors:", err)
    assert report["poses"]["matching"] == "exhaustive"
    assert report["poses"]["registered_fraction"] >= 0.9
    assert err["rotation_deg_mean"] <= 1.0
    assert err["centre_rel_mean"] <= 0.02


@pytest.mark.slow
@pytest.mark.parametrize("clip", ["skate.mp4", "backpack.mp4"])
def test_real_clip_registers_most_frames(clip, tmp_path):
    path = shared_data(f"clips/{clip}")
    report = prepare(path, tmp_path / "scene", PrepareOptions(selection=FrameSelection(max_frames=48)))
    saved = read_json(tmp_path / "scene" / "report.json")
    print(clip, "registered", saved["poses"]["registered"], "/", saved["poses"]["total"],
          "in", saved["timings_s"]["total"], "s")
    assert saved["source"]["working_size"][1] == 288
    assert saved["poses"]["total"] <= 48
    assert saved["poses"]["registered_fraction"] >= 0.9
    assert len(read_json(tmp_path / "scene" / "transforms.json")["frames"]) == saved["poses"]["registered"]
    assert report["status"] == "done"
