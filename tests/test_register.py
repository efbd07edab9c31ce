"""Frames registered by tracking a model's points with optical flow (`prepare/register.py`), against the
synthetic capture's true cameras."""
import numpy as np

from nsff_core.cameras import Intrinsics, pixel_rays
from nsff_core.files import read_json
from nsff_core.images import read_rgb
from nsff_core.pose_eval import rotation_angle_deg
from nsff_core.prepare.flow import FlowEstimator
from nsff_core.prepare.register import Registration, carry, register_by_flow


def test_carry_moves_pixels_along_the_flow():
    flow = np.zeros((4, 6, 2), np.float32)
    flow[..., 0] = np.arange(6, dtype=np.float32)  # each column moves right by its index
    valid = np.ones((4, 6), bool)
    valid[0, 1] = False
    uv = np.array([[2.5, 1.5], [1.5, 0.5], [5.5, 2.5], [3.0, 2.5]])  # a centre; an inconsistent one; leaves; between
    out, kept = carry(uv, flow, valid)
    np.testing.assert_allclose(out[0], [4.5, 1.5])
    np.testing.assert_allclose(out[3], [5.5, 2.5])  # flow interpolated halfway between columns 2 and 3
    np.testing.assert_array_equal(kept, [True, False, False, True])  # 5.5 + 5 = 10.5 is outside the 6-px image


def _points_seen_by(frame: dict, depth: np.ndarray, static: np.ndarray, intr: Intrinsics, step: int = 6):
    """World points [n, 3] of a frame's static pixels on a grid, from the true depth, and their pixels [n, 2]."""
    c2w = np.array(frame["transform_matrix"])
    o, d = pixel_rays(c2w, intr)
    rows, cols = np.mgrid[step // 2:depth.shape[0]:step, step // 2:depth.shape[1]:step]
    keep = static[rows, cols]
    rows, cols = rows[keep], cols[keep]
    # depth is along the view axis: the ray's length is depth / cos(angle to the axis)
    axis = -c2w[:3, 2]
    t = depth[rows, cols] / (d[rows, cols] @ axis)
    return o[rows, cols] + t[:, None] * d[rows, cols], np.stack([cols + 0.5, rows + 0.5], -1)


def test_frames_left_out_are_placed_where_the_true_cameras_are(synthetic):
    tf = read_json(synthetic / "train" / "transforms.json")
    frames, intr = tf["frames"], Intrinsics.from_json(tf)
    images = [read_rgb(synthetic / "train" / f["file_path"]) for f in frames]
    true = [np.array(f["transform_matrix"]) for f in frames]
    first, last = 12, 20  # a model of the middle frames, as COLMAP leaves it on a hard clip
    points, obs = [], {}
    for k in (first, last):
        gt = np.load(synthetic / "train" / "gt" / f"{k:05d}.npz")
        X, uv = _points_seen_by(frames[k], gt["depth"], ~gt["dynamic"], intr)
        obs[k] = (uv, sum(len(p) for p in points) + np.arange(len(X)))
        points.append(X)
    pts = np.concatenate(points)
    reg = Registration({k: true[k] for k in range(first, last + 1)}, pts, np.zeros((len(pts), 3), np.uint8), obs)
    register_by_flow(images, reg, intr.matrix(), FlowEstimator())
    assert sorted(reg.c2w) == list(range(len(frames)))
    extent = np.ptp(np.stack(true)[:, :3, 3], axis=0).max()
    rot = [float(rotation_angle_deg(reg.c2w[k][:3, :3].T @ true[k][:3, :3])) for k in range(len(frames))]
    centre = [float(np.linalg.norm(reg.c2w[k][:3, 3] - true[k][:3, 3]) / extent) for k in range(len(frames))]
    print(f"placed by flow: rotation error max {max(rot):.3f} deg, centre error max {max(centre):.4f} of the extent, "
          f"{first} frames before the model and {len(frames) - 1 - last} after it")
    assert max(rot) < 0.5 and max(centre) < 0.02
    assert all(v["placed"] and v["error_px"] < 1.0 for v in reg.by_flow.values())
    assert len(reg.points) > len(pts)  # placed frames triangulated fresh points to go on with
