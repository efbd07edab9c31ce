"""`prepare` on the synthetic clip given as video only: every figure against the exact ground truth."""
import dataclasses

import numpy as np
import pytest

from nsff_core.files import read_json, read_ply
from nsff_core.images import read_mask, read_rgb
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.prepare.quality import against_synthetic
from nsff_core.synthetic import generate
from nsff_core.synthetic.config import STUDIO, SyntheticConfig


def test_poses_flow_depth_masks_against_ground_truth(synthetic_scene, synthetic):
    scene, report = synthetic_scene
    q = against_synthetic(scene, synthetic)
    print("synthetic prepare figures:", q)
    assert q["registered_fraction"] >= 0.95
    # at 256x144 COLMAP's runs spread: 0.04-0.17 deg in 5 runs (stop 51; 0.04-0.06 in three an earlier stop);
    # the 0.15 bound is held at 512x288 below
    assert q["rotation_deg_mean"] <= 0.2
    assert q["centre_rel_mean"] <= 0.005
    assert q["flow_epe_px"] < 1.0
    assert q["depth_disparity_corr"] > 0.5
    assert q["mask_iou"] > 0.4


@pytest.mark.parametrize("clip", [
    dataclasses.replace(STUDIO, width=512, height=288),  # a subject on a floor, a 100-degree arc around it
    SyntheticConfig(width=512, height=288),  # the room: movers off the look-at point, a 40-degree arc
], ids=["studio-100deg", "room-40deg"])
def test_poses_within_a_tenth_of_a_degree_and_a_half(clip, tmp_path):
    """Two scenes and arcs at 512x288, 36 frames each (studio 0.038-0.055 deg, room 0.020-0.021 in three runs;
    with COLMAP's radial term left free on these distortion-free clips it traded against the focal length:
    0.19-0.25 deg on the studio at 384x216, 0.14-0.20 with it at 0)."""
    # the clip and its frames' truth alone: no held-out or orbit views (what prepare is scored on is train/)
    generate(tmp_path / "capture", dataclasses.replace(clip, blur_subframes=0, orbit_frames=0, held_out_every=0))
    prepare(tmp_path / "capture" / "clip.mp4", tmp_path / "scene", PrepareOptions())
    q = against_synthetic(tmp_path / "scene", tmp_path / "capture")
    print(f"{clip.set} 512x288, {clip.arc_degrees:g}-degree arc:",
          {k: q[k] for k in ("registered_fraction", "rotation_deg_mean", "centre_rel_mean")})
    assert q["registered_fraction"] >= 0.95
    assert q["rotation_deg_mean"] <= 0.15
    assert q["centre_rel_mean"] <= 0.005
    found = read_json(tmp_path / "scene" / "report.json")["subject"]
    print("the subject:", found, {k: v for k, v in q.items() if k.startswith("subject")})
    if clip.set == "studio":  # found where the cameras aim, though it moves only while it jumps
        assert found["seed"] == "fixation" and found["on_fixation"] >= 0.6
        # its worst frame spreads with COLMAP's runs: 0.50 (stop 52), 0.28 (stop 54, median 0.83); the bound is
        # issue 46's for the worst frame
        assert q["subject_iou_median"] >= 0.7 and q["subject_iou_min"] >= 0.25
    else:  # its movers cross the look-at point: none is the subject the capture circles
        assert found["seed"] == "none" and "subject_iou_median" not in q


def test_scene_layout_and_transforms(synthetic_scene):
    scene, report = synthetic_scene
    tf = read_json(scene / "transforms.json")
    frames = tf["frames"]
    assert report["status"] == "done" and report["poses"]["registered"] == len(frames)
    assert tf["camera_model"] == "PINHOLE" and tf["w"] == 256 and tf["h"] == 144
    times = [f["time"] for f in frames]
    assert times[0] == 0.0 and times[-1] == 1.0 and np.all(np.diff(times) > 0)
    assert [f["frame_index"] for f in frames] == sorted(f["frame_index"] for f in frames)
    np.testing.assert_allclose(np.diff([f["timestamp"] for f in frames]), 1 / 12, atol=1e-3)
    for f in frames[:3] + frames[-2:]:
        assert read_rgb(scene / f["file_path"]).shape == (144, 256, 3)
        fl = np.load(scene / f["flow_path"])
        assert fl["flow_fwd"].shape == (144, 256, 2) and fl["fwd_valid"].dtype == bool
        assert np.load(scene / f["depth_file_path"]).shape == (144, 256)
        assert read_mask(scene / f["mask_path"]).shape == (144, 256)
        assert 0 < f["near"] < f["far"]
    # the last frame has no forward neighbour, the first no backward one
    assert not np.load(scene / frames[-1]["flow_path"])["fwd_valid"].any()
    assert not np.load(scene / frames[0]["flow_path"])["bwd_valid"].any()
    xyz, rgb = read_ply(scene / tf["ply_file_path"])
    assert len(xyz) == report["poses"]["points"] > 100
    assert tf["near"] <= min(f["near"] for f in frames) and tf["normalization"]["scale"] > 0


def test_report_records_what_was_done(synthetic_scene):
    scene, report = synthetic_scene
    saved = read_json(scene / "report.json")
    assert saved["status"] == "done"
    for stage in ("frames", "initial_masks", "poses", "flow", "depth", "motion_masks", "subject", "bounds", "write"):
        assert stage in saved["timings_s"]
    assert saved["depth_prior"]["source"] == "sfm-points"
    assert saved["flow"]["method"] == "opencv-dis"
    assert saved["poses"]["mean_reprojection_error_px"] < 1.0
    assert 0 < saved["motion_masks"]["masked_fraction"] < 0.5
    assert saved["poses"]["failed_frames"] == []
