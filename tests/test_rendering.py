"""Rendering functions against numbers worked out by hand (and NDC / projection against geometry)."""
from __future__ import annotations

import math

import pytest
import torch

from nsff_core import rendering as vr
from nsff_core.blur_kernel import DeformableSparseKernel, blur_composite
from nsff_core.config import KernelConfig
from nsff_core.encodings import positional_encoding
from nsff_core.rays import NDC, camera_rays, ndc_to_world, project, stratified_depths, to_ndc, world_to_ndc

RED, GREEN = torch.tensor([1.0, 0, 0]), torch.tensor([0, 1.0, 0])


def test_deltas_and_alpha():
    s = torch.tensor([[0.0, 0.25, 0.5]])
    d = torch.tensor([[0.0, 0.0, 2.0]])
    delta = vr.sample_deltas(s, d)
    assert torch.allclose(delta[0, :2], torch.tensor([0.5, 0.5]))
    assert delta[0, 2] == pytest.approx(2e10)
    alpha = vr.alpha_from_density(torch.tensor([[math.log(2.0), 0.0]]), torch.tensor([[1.0, 1.0]]))
    assert torch.allclose(alpha, torch.tensor([[0.5, 0.0]]))


def test_two_sample_ray_composite():
    # alpha 0.5 then 0.5: weights 0.5 and 0.5 * 0.5 = 0.25
    rgb, w = vr.composite(torch.tensor([[0.5, 0.5]]), torch.stack([RED, GREEN])[None])
    assert torch.allclose(w, torch.tensor([[0.5, 0.25]]), atol=1e-6)
    assert torch.allclose(rgb, torch.tensor([[0.5, 0.25, 0.0]]), atol=1e-6)


def test_blended_two_sample_ray():
    # sample 1: a_st = 0.5 (1 - 0.5) = 0.25, a_dy = 1.0 * 0.5 = 0.5; T_1 = 1
    # sample 2: a_st = 1.0 * 0.5 = 0.5, a_dy = 0.5 * 0.5 = 0.25; T_2 = (1 - 0.25)(1 - 0.5) = 0.375
    a_st, a_dy, v = torch.tensor([[0.5, 1.0]]), torch.tensor([[1.0, 0.5]]), torch.tensor([[0.5, 0.5]])
    rgb, w_st, w_dy = vr.blended_composite(a_st, RED.expand(1, 2, 3), a_dy, GREEN.expand(1, 2, 3), v)
    assert torch.allclose(w_st, torch.tensor([[0.25, 0.375 * 0.5]]), atol=1e-6)
    assert torch.allclose(w_dy, torch.tensor([[0.5, 0.375 * 0.25]]), atol=1e-6)
    assert torch.allclose(rgb, torch.tensor([[0.25 + 0.1875, 0.5 + 0.09375, 0.0]]), atol=1e-6)


def test_blended_two_sample_ray_in_two_pieces():
    # the ray of test_blended_two_sample_ray composited one sample at a time: the same colour by hand
    a_st, a_dy, v = torch.tensor([[0.5, 1.0]]), torch.tensor([[1.0, 0.5]]), torch.tensor([[0.5, 0.5]])
    terms = vr.sample_terms("full", a_st, RED.expand(1, 2, 3), a_dy, GREEN.expand(1, 2, 3), v)
    s = torch.tensor([[0.2, 0.6]])
    c1, z1, T1 = vr.composite_piece(torch.ones(1), *(x[:, :1] for x in terms), s[:, :1])
    assert torch.allclose(T1, torch.tensor([0.375]), atol=1e-6)  # (1 - 0.25)(1 - 0.5)
    c2, z2, T2 = vr.composite_piece(T1, *(x[:, 1:] for x in terms), s[:, 1:])
    assert torch.allclose(c1 + c2, torch.tensor([[0.25 + 0.1875, 0.5 + 0.09375, 0.0]]), atol=1e-6)
    # depth: weights (0.25 + 0.5) at s = 0.2 and 0.375 (0.5 + 0.25) at s = 0.6
    assert torch.allclose(z1 + z2, torch.tensor([0.75 * 0.2 + 0.375 * 0.75 * 0.6]), atol=1e-6)
    assert torch.allclose(T2, torch.tensor([0.375 * 0.5 * 0.75]), atol=1e-6)


@pytest.mark.parametrize("mode", ["full", "static", "dynamic"])
def test_composite_in_pieces_equals_one_pass(mode):
    g = torch.Generator().manual_seed(3)
    R, S = 5, 12
    a_st, a_dy, v = (torch.rand(R, S, generator=g) for _ in range(3))
    c_st, c_dy = torch.rand(R, S, 3, generator=g), torch.rand(R, S, 3, generator=g)
    s = torch.sort(torch.rand(R, S, generator=g), -1).values
    if mode == "full":
        want, w_st, w_dy = vr.blended_composite(a_st, c_st, a_dy, c_dy, v)
        want_depth = vr.expected_value(w_st + w_dy, s)
    else:
        want, w = vr.composite(a_st, c_st) if mode == "static" else vr.composite(a_dy, c_dy)
        want_depth = vr.expected_value(w, s)
    terms = vr.sample_terms(mode, a_st, c_st, a_dy, c_dy, v)
    rgb, depth, T = torch.zeros(R, 3), torch.zeros(R), torch.ones(R)
    for lo, hi in [(0, 4), (4, 8), (8, 12)]:
        c, z, T = vr.composite_piece(T, *(x[:, lo:hi] for x in terms), s[:, lo:hi])
        rgb, depth = rgb + c, depth + z
    assert torch.allclose(rgb, want, atol=1e-6) and torch.allclose(depth, want_depth, atol=1e-6)


def test_blend_one_is_the_dynamic_render():
    a_st, a_dy = torch.rand(4, 6), torch.rand(4, 6)
    c_dy = torch.rand(4, 6, 3)
    rgb, w_st, _ = vr.blended_composite(a_st, torch.rand(4, 6, 3), a_dy, c_dy, torch.ones(4, 6))
    assert torch.allclose(rgb, vr.composite(a_dy, c_dy)[0], atol=1e-6)
    assert w_st.abs().max() == 0


def test_disocclusion_weight_stops_gradient():
    w = torch.tensor([[0.5, 0.25]], requires_grad=True)
    p = torch.tensor([[0.2, 1.0]], requires_grad=True)
    W = vr.disocclusion_weight(w, p)
    assert W.item() == pytest.approx(0.5 * 0.8)
    W.sum().backward()
    assert w.grad is None or w.grad.abs().max() == 0
    assert torch.allclose(p.grad, torch.tensor([[-0.5, -0.25]]))


def test_ray_points_to_pixels_known_flow():
    # One-hot weights pick the sample at world (0, 0, -2) moved by +0.5 in x. Camera i at the origin,
    # camera j shifted by +1 in x; fx = 100, cx = 50: u_j = 100 (0.5 - 1) / 2 + 50 = 25.
    ndc = NDC(ax=2.0, ay=2.0)
    x = world_to_ndc(torch.tensor([[[0.0, 0.0, -4.0], [0.5, 0.0, -2.0]]]), ndc)
    cj = torch.eye(4)
    cj[0, 3] = 1.0
    px = vr.ray_points_to_pixels(torch.tensor([[0.0, 1.0]]), x,
                                 lambda X: project(ndc_to_world(X, ndc), cj, 100.0, 100.0, 50.0, 40.0)[0])
    assert torch.allclose(px, torch.tensor([[25.0, 40.0]]), atol=1e-4)


def test_ndc_round_trip_and_rays():
    ndc = NDC(ax=1.7, ay=2.9)
    x = torch.tensor([[0.3, -0.2, -1.5], [-2.0, 1.0, -30.0]])
    assert torch.allclose(ndc_to_world(world_to_ndc(x, ndc), ndc), x, atol=1e-5)
    # z_ndc = 1 is infinitely far: finite, far away and in front (no 0 / 0 for a ray that sees only sky)
    far = ndc_to_world(torch.tensor([[0.1, 0.0, 1.0]]), ndc)
    assert torch.isfinite(far).all() and far[0, 2] < -1e5
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([0.1, 0.2, 0.05])
    o, d = camera_rays(c2w, 80.0, 80.0, 64.0, 36.0, torch.tensor([[10.0, 20.0], [64.0, 36.0]]))
    on, dn = to_ndc(o, d, ndc)
    assert torch.allclose(on[:, 2], torch.tensor([-1.0, -1.0]))
    # a world point along each ray lands on the NDC ray o_ndc + s d_ndc
    for k in range(2):
        p = world_to_ndc(o[k] + 3.0 * d[k], ndc)
        s = (p[2] - on[k, 2]) / dn[k, 2]
        assert torch.allclose(on[k] + s * dn[k], p, atol=1e-5)
        assert 0 < s < 1


def test_camera_rays_project_back_to_their_pixels():
    c2w = torch.tensor([[0.0, 0, 1, 0.5], [0, 1, 0, -0.2], [-1, 0, 0, 0.3], [0, 0, 0, 1]])
    uv = torch.tensor([[3.5, 7.5], [100.25, 60.0]])
    o, d = camera_rays(c2w, 90.0, 95.0, 64.0, 36.0, uv)
    px, z = project(o + 2.5 * d, c2w, 90.0, 95.0, 64.0, 36.0)
    assert torch.allclose(px, uv, atol=1e-4)
    assert torch.allclose(z, torch.full((2,), 2.5), atol=1e-5)  # d has camera-z component -1


def test_stratified_depths_bins():
    s = stratified_depths(5, 4, perturb=True)
    bins = torch.floor(s * 4)
    assert torch.equal(bins, torch.arange(4.0).expand(5, 4))
    assert torch.allclose(stratified_depths(1, 4, perturb=False), torch.tensor([[0.125, 0.375, 0.625, 0.875]]))


def test_positional_encoding():
    x = torch.tensor([[0.5, -1.0]])
    pe = positional_encoding(x, 2)
    expect = [0.5, -1.0, math.sin(0.5), math.sin(-1.0), math.cos(0.5), math.cos(-1.0),
              math.sin(1.0), math.sin(-2.0), math.cos(1.0), math.cos(-2.0)]
    assert torch.allclose(pe, torch.tensor([expect]), atol=1e-6)


def test_blur_composite_known_kernel():
    # two rays, weights 1/2: white and black average to 0.5 in linear light -> 0.5 ** (1 / 2.2) on screen
    out = blur_composite(torch.tensor([[[1.0, 1, 1], [0.0, 0, 0]]]), torch.tensor([[0.5, 0.5]]))
    assert torch.allclose(out, torch.full((1, 3), 0.5 ** (1 / 2.2)), atol=1e-5)
    # one ray with all the weight passes its colour through
    c = torch.tensor([[[0.3, 0.6, 0.9], [1.0, 0.0, 0.5]]])
    assert torch.allclose(blur_composite(c, torch.tensor([[1.0, 0.0]])), c[:, 0], atol=1e-5)


def test_kernel_outputs():
    torch.manual_seed(0)
    k = DeformableSparseKernel(3, KernelConfig(enabled=True, points=5))
    kr = k(torch.tensor([0, 2]), torch.tensor([[10.5, 4.5], [100.5, 50.5]]), 128, 72)
    assert kr.pixel_offsets.shape == (2, 5, 2) and kr.origin_offsets.shape == (2, 5, 2)
    assert torch.allclose(kr.weights.sum(-1), torch.ones(2))
    assert torch.equal(kr.point_offset_0, kr.pixel_offsets[:, 0])
    # canonical points start near the pixel (randn * 0.1 through tanh * 10 px) and the origin moves little
    assert kr.pixel_offsets.abs().max() < 10 + 2
    assert kr.origin_offsets.abs().max() < 0.05


def _splat(samples, L, W, H, C=3):
    buf = torch.zeros(L, W * H, C + 2)
    for px, layer, alpha, val, static in samples:
        vr.splat_to_layers(buf, torch.tensor(px), torch.tensor(layer), torch.tensor(alpha), val, W, static)
    return vr.composite_layers(buf, W)


def test_splat_layers_composite_front_to_back():
    # the nearer layer (0, green, alpha 0.5) in front of layer 1 (red, 0.5), listed back to front
    img, acc = _splat([([[0.5, 0.5]], [1], [0.5], RED[None], False), ([[0.5, 0.5]], [0], [0.5], GREEN[None], False)],
                      2, 2, 1)
    assert torch.allclose(img[0, 0], torch.tensor([0.25, 0.5, 0.0]), atol=1e-5)
    assert acc[0, 0] == pytest.approx(0.75, abs=1e-5)
    assert img[0, 1].abs().max() == 0


def test_two_frames_mix_in_each_layer_under_one_transmittance():
    # frame n: dynamic red at alpha 0.5 in the near layer; frame n+1: opaque static green in the far layer.
    # r = 0.5, NSFF's rule by hand: layer 0 P = 0.5 * 0.5 red, 1 - A = 0.5 * 0.5 + 0.5 * 1 = 0.75; layer 1
    # P = 0.5 green seen through 0.75: (0.25, 0.375, 0). Two images cross-faded would give (0.25, 0.5, 0).
    bufs = torch.zeros(2, 2, 1, 5)
    vr.splat_to_layers(bufs[0], torch.tensor([[0.5, 0.5]]), torch.tensor([0]), torch.tensor([0.5]), RED[None], 1,
                       static=False)
    vr.splat_to_layers(bufs[1], torch.tensor([[0.5, 0.5]]), torch.tensor([1]), torch.tensor([1.0]), GREEN[None], 1,
                       static=True)
    img, acc = vr.composite_layers(bufs, 1, torch.tensor([0.5, 0.5]))
    assert torch.allclose(img[0, 0], torch.tensor([0.25, 0.375, 0.0]), atol=1e-5)
    assert acc[0, 0] == pytest.approx(0.25 + 0.75 * 0.5, abs=1e-5)
    # a mix of one frame is that frame's own composite
    for f in (0, 1):
        one = vr.composite_layers(bufs, 1, torch.tensor([1.0 - f, float(f)]))
        own = vr.composite_layers(bufs[f], 1)
        assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(one, own))


def test_splat_between_pixels_is_bilinear():
    # u = 1.0 lies halfway between the centres of columns 0 (0.5) and 1 (1.5): half the opacity on each
    img, acc = _splat([([[1.0, 0.5]], [0], [0.8], RED[None], False)], 1, 3, 1)
    assert torch.allclose(acc[0], torch.tensor([0.4, 0.4, 0.0]), atol=1e-5)
    assert torch.allclose(img[0, :, 0], torch.tensor([0.4, 0.4, 0.0]), atol=1e-5)


def test_splat_on_grid_equals_the_blended_render():
    torch.manual_seed(1)
    R, S, W, H = 6, 9, 3, 2
    a_st, a_dy, v = torch.rand(R, S) * 0.6, torch.rand(R, S) * 0.6, torch.rand(R, S)
    c_st, c_dy = torch.rand(R, S, 3), torch.rand(R, S, 3)
    ref, _, _ = vr.blended_composite(a_st, c_st, a_dy, c_dy, v)
    u = (torch.arange(R) % W).float() + 0.5
    px = torch.stack([u, (torch.arange(R) // W).float() + 0.5], -1)[:, None].expand(R, S, 2).reshape(-1, 2)
    layer = torch.arange(S).expand(R, S).reshape(-1)
    buf = torch.zeros(S, W * H, 5)
    vr.splat_to_layers(buf, px, layer, (a_dy * v).reshape(-1), c_dy.reshape(-1, 3), W, static=False)
    vr.splat_to_layers(buf, px, layer, (a_st * (1 - v)).reshape(-1), c_st.reshape(-1, 3), W, static=True)
    img, _ = vr.composite_layers(buf, W)
    assert torch.allclose(img.reshape(-1, 3), ref, atol=1e-5)


def test_overlapping_splats_saturate_at_full_opacity():
    # two opaque samples on one pixel and layer: the layer is opaque (not 2x), colour their average
    img, acc = _splat([([[0.5, 0.5]], [0], [1.0], RED[None], False), ([[0.5, 0.5]], [0], [1.0], GREEN[None], True)],
                      1, 1, 1)
    assert acc[0, 0] == pytest.approx(1.0, abs=1e-5)
    assert torch.allclose(img[0, 0], torch.tensor([0.5, 0.5, 0.0]), atol=1e-5)


def test_opacity_normalised():
    s = torch.tensor([[0.2, 0.4, 0.6], [0.2, 0.4, 0.6]])
    w = torch.tensor([[0.0, 0.25, 0.25], [0.0, 0.0, 0.0]])  # half opaque, its weight at 0.4 and 0.6
    assert torch.allclose(vr.opacity_normalised(w, s), torch.tensor([0.5, 0.0]))
    # points [R, S, 3]: the first ray's mean of its last two points, the empty ray at 0
    x = torch.stack([s, 2 * s, -s], -1)
    assert torch.allclose(vr.opacity_normalised(w, x), torch.tensor([[0.5, 1.0, -0.5], [0.0, 0.0, 0.0]]))
