"""Depth prior, bounds, normalisation, point clouds and the loading of local flow / depth weights."""
import numpy as np
import pytest
import torch

from nsff_core.files import read_ply, write_ply
from nsff_core.prepare.bounds import average_pose, depth_bounds, normalization, normalize_poses
from nsff_core.prepare.depth import MonocularDepth, align_scale_shift, aligned_correlation, densify, monocular_depth
from nsff_core.prepare.flow import TorchScriptFlow, make_estimator


def test_densify_reproduces_a_plane_exactly():
    # A fronto-parallel plane tilted in disparity: disparity = 0.1 + 0.001 u is linear, so is its interpolation.
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, [64, 48], size=(300, 2))
    z = 1.0 / (0.1 + 0.001 * uv[:, 0])
    dense = densify(uv, z, 64, 48)
    u = np.arange(64) + 0.5
    inner = dense[8:40, 8:56]
    np.testing.assert_allclose(inner, np.broadcast_to(1.0 / (0.1 + 0.001 * u[8:56]), inner.shape), rtol=1e-3)


def test_scale_shift_alignment_hand_worked():
    pred = np.array([0.0, 1.0, 2.0, 3.0])
    s, b = align_scale_shift(pred, 2 * pred + 5)
    assert s == pytest.approx(2) and b == pytest.approx(5)
    assert aligned_correlation(pred, 2 * pred + 5) == pytest.approx(1.0)
    assert aligned_correlation(pred, -pred) == pytest.approx(-1.0)


def test_depth_bounds_are_percentiles():
    d = np.arange(1, 101, dtype=float)
    near, far = depth_bounds(d)
    assert near == pytest.approx(np.percentile(d, 5)) and far == pytest.approx(np.percentile(d, 95))
    assert near == pytest.approx(5.95)


def test_normalization_recentres_and_scales():
    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, :3, 3] = [[1, 2, 3], [3, 2, 3], [2, 2, 3]]
    avg = average_pose(c2w)
    np.testing.assert_allclose(avg[:3, 3], [2, 2, 3])
    norm = normalization(c2w, near=2.0)
    assert norm["scale"] == pytest.approx(1 / 1.8)
    out = normalize_poses(c2w, norm)
    np.testing.assert_allclose(out[:, :3, 3], [[-1 / 1.8, 0, 0], [1 / 1.8, 0, 0], [0, 0, 0]], atol=1e-12)


def test_ply_round_trip(tmp_path):
    xyz = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    rgb = np.random.default_rng(2).integers(0, 255, (50, 3)).astype(np.uint8)
    write_ply(tmp_path / "p.ply", xyz, rgb)
    a, b = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(a, xyz)
    np.testing.assert_array_equal(b, rgb)
    assert (tmp_path / "p.ply").read_bytes().startswith(b"ply\nformat binary_little_endian")


class _ShiftFlow(torch.nn.Module):
    """A stand-in flow network with a known answer: 2 px right, 1 px down everywhere."""

    def forward(self, a: torch.Tensor, b: torch.Tensor):
        flow = torch.zeros(a.shape[0], 2, a.shape[2], a.shape[3])
        flow[:, 0] = 2.0
        flow[:, 1] = 1.0
        return [flow * 0.5, flow]  # refinements; the last one counts


class _Brightness(torch.nn.Module):
    """A stand-in depth network: disparity = image brightness, at half resolution."""

    def forward(self, x: torch.Tensor):
        return torch.nn.functional.avg_pool2d(x.mean(1, keepdim=True), 2)


def test_torchscript_flow_weights_are_loaded_and_used(tmp_path):
    path = tmp_path / "flow.pt"
    torch.jit.script(_ShiftFlow()).save(str(path))
    est = make_estimator(path)
    assert isinstance(est, TorchScriptFlow) and est.name == "torchscript:flow.pt"
    img = np.zeros((16, 20, 3), np.uint8)
    f = est(img, img)
    assert f.shape == (16, 20, 2)
    np.testing.assert_allclose(f[..., 0], 2.0)
    np.testing.assert_allclose(f[..., 1], 1.0)
    pair = est.pair(img, img)  # fwd (2, 1) and bwd (2, 1) are not inverse: inconsistent
    assert not pair.fwd_valid.any()


def test_torchscript_depth_weights_are_aligned_to_sparse_points(tmp_path):
    path = tmp_path / "depth.pt"
    torch.jit.script(_Brightness()).save(str(path))
    model = MonocularDepth(path)
    img = np.tile(np.linspace(50, 250, 32, dtype=np.uint8)[None, :, None], (24, 1, 3))
    disp = model.disparity(img)
    assert disp.shape == (24, 32)
    # sparse points whose true disparity is 3 * brightness + 0.1 fix the scale and shift
    uv = np.array([[u + 0.5, 10.5] for u in range(0, 32, 3)])
    true_disp = 3 * disp[10, uv[:, 0].astype(int)] + 0.1
    depth = monocular_depth(model, img, uv, 1 / true_disp)
    np.testing.assert_allclose(1 / depth[10, ::3], true_disp, rtol=1e-4)


def test_unreadable_weights_are_named(tmp_path):
    from nsff_core.prepare.errors import PrepareError

    bad = tmp_path / "bad.pt"
    bad.write_text("not a model")
    with pytest.raises(PrepareError, match="bad.pt is not a TorchScript model"):
        make_estimator(bad)
