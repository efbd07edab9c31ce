"""`prepare` on real data from ../shared/data: LLFF fern photos (reference poses) and two real clips."""
import numpy as np
import pytest

from nsff_core.files import read_json
from nsff_core.pose_eval import pose_errors
from nsff_core.prepare.options import FrameSelection
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.prepare.quality import scene_poses
from tests.conftest import shared_data
from tests.test_known_poses import _llff_reference

pytestmark = pytest.mark.long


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
    report = prepare(path, tmp_path / "scene", PrepareOptions(selection=FrameSelection(max_frames=32)))
    saved = read_json(tmp_path / "scene" / "report.json")
    print(clip, "registered", saved["poses"]["registered"], "/", saved["poses"]["total"],
          "in", saved["timings_s"]["total"], "s")
    assert saved["source"]["working_size"][1] == 288
    assert saved["poses"]["total"] <= 32
    assert saved["poses"]["registered_fraction"] >= 0.9
    # mapped again only while the largest model lacks frames (skate's first try held all 31 beside a stray model)
    p = saved["poses"]
    assert p["mapping_attempts"] == 1 or p["registered_by_colmap"] < p["total"], p
    assert len(read_json(tmp_path / "scene" / "transforms.json")["frames"]) == saved["poses"]["registered"]
    assert report["status"] == "done"


@pytest.mark.slow
def test_twelve_frames_of_skate_at_144_px_are_placed(tmp_path):
    """Few frames at a small working size (`bullettime prepare skate.mp4 --max-frames 12 --height 144`): once 7 of
    12 placed, three runs of three, when COLMAP read the frames at 144 px and mapped again only after a split."""
    prepare(shared_data("clips/skate.mp4"), tmp_path / "scene",
            PrepareOptions(selection=FrameSelection(max_frames=12, height=144)))
    p = read_json(tmp_path / "scene" / "report.json")["poses"]
    print("skate, 12 frames at 144 px:", {k: p[k] for k in ("registered", "total", "registered_by_colmap",
                                                             "mapping_attempts")})
    assert p["total"] == 12 and p["registered"] >= 11, p


@pytest.mark.slow
def test_a_panning_clip_is_placed_by_tracking_colmaps_points(tmp_path):
    """DAVIS tennis: a camera panning after the player, low parallax, blur. COLMAP places fewer than half of its
    frames; flow tracking places the rest, and the motion masks find the player (its true masks)."""
    import cv2

    from nsff_core.images import read_mask
    from nsff_core.prepare.masks import iou

    clip = shared_data("clips/tennis")
    report = prepare(clip / "frames", tmp_path / "scene", PrepareOptions())
    p = report["poses"]
    print("tennis:", {k: p[k] for k in ("registered", "total", "registered_by_colmap", "flow_registration_error_px",
                                        "mean_reprojection_error_px")})
    assert p["registered_fraction"] >= 0.9 and p["registered_by_colmap"] < p["registered"]
    assert p["mean_reprojection_error_px"] < 1.0 and p["flow_registration_error_px"] < 1.0
    frames = read_json(tmp_path / "scene" / "transforms.json")["frames"]
    ious = []
    for f in frames:
        ours = read_mask(tmp_path / "scene" / f["mask_path"])
        truth = cv2.imread(str(clip / "masks" / f"{f['frame_index']:05d}.png"), cv2.IMREAD_GRAYSCALE) > 127
        ious.append(iou(ours, truth))
    print(f"tennis motion masks against the player's: IoU mean {np.mean(ious):.3f}, min {np.min(ious):.3f}")
    assert np.mean(ious) > 0.3  # the true masks take in the player's long shadow, which flow cannot see


def test_mapping_reports_frames_placed_and_stops_when_the_job_is_canceled(tmp_path):
    """COLMAP's mapping is most of the pose stage: its progress counts the frames placed, never goes back; an
    exception from the progress callback (the worker's Canceled) stops the mapper and comes out of prepare."""
    clip = shared_data("clips/backpack.mp4")
    seen = []
    prepare(clip, tmp_path / "a", PrepareOptions(), lambda stage, f, msg: seen.append((stage, f, msg)))
    mapping = [(f, m) for s, f, m in seen if s == "poses" and "frames placed" in m]
    assert len(mapping) >= 10 and mapping[-1][1].endswith("29 of 29 frames placed")
    fractions = [f for s, f, _ in seen if s == "poses"]
    assert fractions == sorted(fractions)

    class Stop(Exception):
        pass

    after = []

    def cancel_at_five(stage, f, msg):
        if after:
            after.append(msg)
        elif "5 of" in msg:
            after.append(msg)
            raise Stop(msg)

    with pytest.raises(Stop, match="5 of 29 frames placed"):
        prepare(clip, tmp_path / "b", PrepareOptions(), cancel_at_five)
    assert after == ["incremental mapping: 5 of 29 frames placed"]  # nothing ran on after the cancel
