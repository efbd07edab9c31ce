"""Cameras, epipolar geometry, rigid flow, flow consistency, pose alignment: against hand-worked numbers
and the synthetic renderer's exact ground truth."""
import numpy as np
import pytest

from nsff_core.cameras import Intrinsics, look_at, opengl_to_opencv, pixel_rays, project
from nsff_core.images import grow_mask
from nsff_core.pose_eval import align_similarity, pose_errors, rotation_angle_deg
from nsff_core.prepare.flow import consistency_mask, end_point_error, warp
from nsff_core.prepare.masks import (
    agreed_motion, clean_mask, depth_from_flow, epipolar_distance, flow_residual, fundamental_from_flow,
    fundamental_from_poses, iou, rigid_flow,
)

INTR = Intrinsics(100.0, 100.0, 32.0, 24.0, 64, 48)


def test_project_hand_worked():
    c2w = np.eye(4)  # OpenGL: camera at origin looking down -z
    uv, z = project(np.array([[1.0, 1.0, -2.0]]), c2w, INTR.matrix())
    # x_cv = 1, y_cv = -1 (y flips), z_cv = 2 -> u = 100 * 0.5 + 32 = 82, v = 100 * -0.5 + 24 = -26
    np.testing.assert_allclose(uv, [[82.0, -26.0]])
    np.testing.assert_allclose(z, [2.0])


def test_pixel_rays_hit_what_project_says():
    c2w = look_at([1.0, 0.5, 3.0], [0.0, 0.0, 0.0])
    o, d = pixel_rays(c2w, INTR)
    pts = o + 5.0 * d
    uv, z = project(pts.reshape(-1, 3), c2w, INTR.matrix())
    grid = np.stack(np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5), -1).reshape(-1, 2)
    np.testing.assert_allclose(uv, grid, atol=1e-9)
    assert (z > 0).all()


def test_opengl_opencv_is_an_involution():
    c2w = look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(opengl_to_opencv(opengl_to_opencv(c2w)), c2w)
    # the OpenCV camera looks along +z, i.e. the OpenGL camera's -z
    np.testing.assert_allclose(opengl_to_opencv(c2w)[:3, 2], -c2w[:3, 2])


def test_consistency_mask_hand_worked():
    fwd = np.zeros((4, 6, 2), np.float32)
    fwd[..., 0] = 1.0  # everything moves 1 px right
    bwd = np.zeros_like(fwd)
    bwd[..., 0] = -1.0  # and back
    ok = consistency_mask(fwd, bwd)
    # |f + b| = 0 < 0.5 * 2 + 0.5 everywhere whose target stays inside the 6-px-wide image
    assert ok[:, :5].all()
    assert not ok[:, 5].any()  # x + f = 6.5 > 6: leaves the image
    bwd[..., 0] = 2.0  # inconsistent: |1 + 2| = 3 > 0.5 * 3 + 0.5 = 2
    assert not consistency_mask(fwd, bwd).any()


def test_warp_shifts_by_flow():
    field = np.arange(20, dtype=np.float32).reshape(4, 5, 1)
    flow = np.zeros((4, 5, 2), np.float32)
    flow[..., 0] = 1.0
    out = warp(field, flow).reshape(4, 5)
    np.testing.assert_allclose(out[:, :4], field[:, 1:, 0])


def test_epipolar_distance_hand_worked():
    # Pure x-translation between rectified cameras: F = [[0,0,0],[0,0,-1],[0,1,0]]: epipolar lines are rows.
    F = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    flow = np.zeros((3, 3, 2))
    flow[..., 0] = 5.0  # along the line: distance 0
    flow[1, 1] = [2.0, 3.0]  # 3 px off the row
    d = epipolar_distance(flow, F)
    assert d[1, 1] == pytest.approx(3.0)
    d[1, 1] = 0
    np.testing.assert_allclose(d, 0, atol=1e-12)


def _synthetic_pair(synthetic, i, j):
    from nsff_core.files import read_json

    meta = read_json(synthetic / "train" / "transforms.json")
    K = Intrinsics.from_json(meta).matrix()
    c2w = [np.array(meta["frames"][k]["transform_matrix"]) for k in (i, j)]
    gt = np.load(synthetic / "train" / "gt" / f"{i:05d}.npz")
    return K, c2w, gt


def test_rigid_flow_equals_ground_truth_on_static_pixels(synthetic):
    K, (ci, cj), gt = _synthetic_pair(synthetic, 10, 11)
    pred = rigid_flow(gt["depth"], ci, cj, K, K)
    static = ~gt["dynamic"]
    assert end_point_error(pred, gt["flow_fwd"], static) < 1e-3
    assert end_point_error(pred, gt["flow_fwd"], gt["dynamic"]) > 0.5  # moving pixels are not rigid


def test_fundamental_from_poses_holds_on_static_matches(synthetic):
    K, (ci, cj), gt = _synthetic_pair(synthetic, 10, 11)
    F = fundamental_from_poses(ci, cj, K, K)
    d = epipolar_distance(gt["flow_fwd"], F)
    assert np.percentile(d[~gt["dynamic"]], 99) < 1e-3
    assert np.median(d[gt["dynamic"]]) > 0.05


def test_fundamental_from_flow_matches_the_true_geometry(synthetic):
    K, (ci, cj), gt = _synthetic_pair(synthetic, 5, 6)
    F = fundamental_from_flow(gt["flow_fwd"], ~gt["dynamic"])
    d = epipolar_distance(gt["flow_fwd"], F)
    assert np.median(d[~gt["dynamic"]]) < 0.05


def test_depth_from_flow_hand_worked():
    # camera j 1 unit to the right of camera i (OpenGL x), same K: a point at depth z moves f * 1 / z px left
    cj = np.eye(4)
    cj[0, 3] = 1.0
    flow = np.zeros((48, 64, 2))
    flow[..., 0] = -100.0 / 4.0  # f = 100: depth 4
    flow[0, 0] = [-50.0, 0.0]  # depth 2
    flow[1, 1] = [10.0, 0.0]  # moving right: only a point behind the camera (depth -10) would
    z = depth_from_flow(flow, np.eye(4), cj, INTR.matrix(), INTR.matrix())
    assert z[0, 0] == pytest.approx(2.0) and z[1, 1] == pytest.approx(-10.0)
    z[0, 0], z[1, 1] = 4.0, 4.0
    np.testing.assert_allclose(z, 4.0)


def test_depth_from_flow_is_the_true_depth_on_static_pixels(synthetic):
    K, (ci, cj), gt = _synthetic_pair(synthetic, 10, 11)
    z = depth_from_flow(gt["flow_fwd"].astype(np.float64), ci, cj, K, K)
    static = ~gt["dynamic"]
    assert np.median((np.abs(z - gt["depth"]) / gt["depth"])[static]) < 1e-3
    # the three-view test: frame 10's depth from its flow to 11 predicts its flow to 9 where static, not where
    # the movers are
    _, (_, c9), _ = _synthetic_pair(synthetic, 10, 9)
    pred = rigid_flow(z, ci, c9, K, K)
    assert end_point_error(pred, gt["flow_bwd"], static) < 0.05
    assert end_point_error(pred, gt["flow_bwd"], gt["dynamic"]) > 0.5


def test_flow_residual_and_agreed_motion_hand_worked():
    flow = np.zeros((1, 3, 2))
    flow[0, 1] = [3.0, 4.0]  # 5 px from a predicted 0
    flow[0, 2] = [12.0, 0.0]  # 2 px from a predicted 10: under 1.5 + 0.25 * 10 = 4
    pred = np.zeros((1, 3, 2))
    pred[0, 2] = [10.0, 0.0]
    np.testing.assert_array_equal(flow_residual(flow, pred, 1.5, 0.25), [[False, True, False]])
    pred[0, 1] = np.nan  # nothing predicted: no evidence
    np.testing.assert_array_equal(flow_residual(flow, pred, 1.5, 0.25), [[False, False, False]])
    # pixels: moving to both / to one of two consistent neighbours / to the only consistent one / no neighbour
    fwd, fwd_valid = np.array([[True, True, True, False]]), np.array([[True, True, True, False]])
    bwd, bwd_valid = np.array([[True, False, False, False]]), np.array([[True, True, False, False]])
    np.testing.assert_array_equal(agreed_motion([(fwd, fwd_valid), (bwd, bwd_valid)]),
                                  [[True, False, True, False]])


def test_grow_mask_by_a_disc():
    one = np.zeros((21, 21), bool)
    one[10, 10] = True
    grown = grow_mask(one, 2)
    # radius 2: the 5x5 square less two pixels at each corner, 25 - 8 = 17 pixels
    assert grown.dtype == bool and grown.sum() == 17
    assert grown[8, 10] and grown[10, 12] and grown[9, 9] and not grown[8, 8] and not grown[12, 11]
    assert not grown[7, 10]
    assert (grow_mask(one, 0) == one).all()


def test_clean_mask_and_iou():
    raw = np.zeros((20, 20), bool)
    raw[5:12, 5:12] = True
    raw[0, 19] = True  # speckle
    m = clean_mask(raw, 0)
    assert not m[0, 19] and m[5:12, 5:12].all()
    assert clean_mask(raw, 2).sum() > m.sum()
    a = np.zeros((4, 4), bool); a[:2] = True
    b = np.zeros((4, 4), bool); b[1:3] = True
    assert iou(a, b) == pytest.approx(4 / 12)
    assert iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


def _random_cameras(n=10, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([look_at(rng.normal(size=3) * 2 + [0, 0, 5], [0, 0, 0]) for _ in range(n)])


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def test_pose_errors_zero_after_a_similarity():
    ref = _random_cameras()
    S = np.eye(4)
    S[:3, :3] = _rot([1, 2, 3], 40)
    S[:3, 3] = [3, -1, 2]
    est = S @ ref
    est[:, :3, 3] *= 0.37  # scale the centres too: (s R x + t)
    err = pose_errors(est, ref)
    assert err["rotation_deg_max"] < 1e-4 and err["centre_rel_max"] < 1e-9
    assert err["scale"] == pytest.approx(1 / 0.37)


def test_pose_errors_measure_a_known_perturbation():
    ref = _random_cameras()
    est = ref.copy()
    est[3, :3, :3] = est[3, :3, :3] @ _rot([0, 1, 0], 2.0)  # one camera turned by 2 degrees
    err = pose_errors(est, ref)
    assert 1.5 < err["rotation_deg_max"] <= 2.0 + 1e-9
    assert rotation_angle_deg(_rot([1, 0, 0], 30)) == pytest.approx(30)
    # small angles keep their digits (arccos of the trace gave ~1e-6 deg for any angle below that), and so do
    # angles near a half turn
    for deg in (1e-9, 1e-5, 179.9, 180.0):
        assert rotation_angle_deg(_rot([1, 2, 3], deg)) == pytest.approx(deg, rel=1e-6)
    assert rotation_angle_deg(np.eye(3)) == 0.0
    s, R, t = align_similarity(ref, ref)
    assert s == pytest.approx(1) and np.allclose(R, np.eye(3)) and np.allclose(t, 0)
