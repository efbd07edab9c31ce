"""The synthetic capture: files present, ground truth self-consistent, the clip a real H.264 video."""
import cv2
import numpy as np
import pytest

from nsff_core.files import read_json
from nsff_core.images import read_rgb
from nsff_core.prepare.flow import warp
from nsff_core.synthetic import generate
from nsff_core.synthetic.capture import SyntheticConfig


def test_layout_and_counts(synthetic):
    cfg = SyntheticConfig()
    meta = read_json(synthetic / "meta.json")
    train = read_json(synthetic / "train" / "transforms.json")
    assert len(train["frames"]) == cfg.frames == meta["frames"]
    times = [f["time"] for f in train["frames"]]
    assert times[0] == 0.0 and times[-1] == 1.0 and np.all(np.diff(times) > 0)
    held = read_json(synthetic / "held_out" / "transforms.json")["frames"]
    assert len(held) == meta["held_out_views"] > 0
    train_times = set(times)
    assert all(h["time"] in train_times for h in held)  # same times, other angles
    orbit = read_json(synthetic / "orbit" / "transforms.json")["frames"]
    assert len(orbit) == cfg.orbit_frames and len({f["time"] for f in orbit}) == 1
    centres = np.array([f["transform_matrix"] for f in orbit])[:, :3, 3]
    train_c = np.array([f["transform_matrix"] for f in train["frames"]])[:, :3, 3]
    assert np.ptp(centres[:, 0]) > np.ptp(train_c[:, 0])  # the orbit sweeps past the captured arc
    assert 0.02 < meta["dynamic_fraction"] < 0.5


def test_clip_is_h264_with_every_frame(synthetic):
    cap = cv2.VideoCapture(str(synthetic / "clip.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == SyntheticConfig().frames
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 256 and int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == 144
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    assert fourcc in ("avc1", "h264")
    head = (synthetic / "clip.mp4").read_bytes()[:64]
    assert b"ftyp" in head and b"moov" in (synthetic / "clip.mp4").read_bytes()[:4096]  # +faststart


def test_ground_truth_flow_warps_next_frame_onto_this_one(synthetic):
    i = 12
    a = read_rgb(synthetic / "train" / "images" / f"{i:05d}.png").astype(np.float32)
    b = read_rgb(synthetic / "train" / "images" / f"{i + 1:05d}.png").astype(np.float32)
    gt = np.load(synthetic / "train" / "gt" / f"{i:05d}.npz")
    warped = warp(b, gt["flow_fwd"])
    err = np.abs(warped - a).mean(-1)
    assert np.median(err) < 0.25 * np.median(np.abs(b - a).mean(-1))
    back = np.load(synthetic / "train" / "gt" / f"{i + 1:05d}.npz")["flow_bwd"]
    # forward then backward returns home on most pixels (all but occlusions)
    cycle = np.linalg.norm(gt["flow_fwd"] + warp(back, gt["flow_fwd"]), axis=-1)
    assert np.mean(cycle < 0.1) > 0.9


def test_depth_matches_camera_geometry(synthetic):
    meta = read_json(synthetic / "train" / "transforms.json")
    gt = np.load(synthetic / "train" / "gt" / "00000.npz")
    # the back wall (z = -11) seen by camera 0: depth of the top-left pixel equals the plane distance
    c2w = np.array(meta["frames"][0]["transform_matrix"])
    assert 1.0 < gt["depth"].min() and gt["depth"].max() < 20.0
    from nsff_core.cameras import Intrinsics, pixel_rays

    intr = Intrinsics.from_json(meta)
    o, d = pixel_rays(c2w, intr, np.array([[2.5, 2.5]]))
    t = (-11.0 - o[0, 2]) / d[0, 2]
    view_axis = -c2w[:3, 2]
    assert abs(gt["depth"][2, 2] - t * d[0] @ view_axis) < 1e-3


def test_blurred_variant_is_blurrier(synthetic):
    def sharpness(p):
        return cv2.Laplacian(cv2.cvtColor(read_rgb(p), cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()

    s = np.mean([sharpness(synthetic / "train" / "images" / f"{i:05d}.png") for i in (5, 15, 25)])
    b = np.mean([sharpness(synthetic / "train_blur" / "images" / f"{i:05d}.png") for i in (5, 15, 25)])
    assert b < 0.7 * s
    assert (synthetic / "clip_blur.mp4").stat().st_size > 0


def test_a_capture_without_views_has_its_frames_alone(tmp_path):
    meta = generate(tmp_path / "c", SyntheticConfig(width=32, height=18, frames=3, held_out_every=0, orbit_frames=0,
                                                    blur_subframes=0, clip=False), workers=1)
    assert meta["held_out_views"] == 0 and meta["orbit_frames"] == 0
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["meta.json", "train"]
    assert len(read_json(tmp_path / "c" / "train" / "transforms.json")["frames"]) == 3
    with pytest.raises(ValueError, match="0 for none"):
        SyntheticConfig(orbit_frames=-1)
