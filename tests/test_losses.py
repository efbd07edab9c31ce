"""Every loss term of eq. 17 and NSFF's regularisers against numbers worked out by hand."""
from __future__ import annotations

import math

import pytest
import torch

from nsff_core import losses as L
from nsff_core.objective import data_decay


def test_color_loss():
    assert L.color_loss(torch.tensor([[0.5, 0.5, 0.5]]), torch.tensor([[0.2, 0.5, 0.9]])).item() == \
        pytest.approx((0.09 + 0 + 0.16) / 3)


def test_photometric_consistency_weights_and_validity():
    target = torch.zeros(1, 3)
    warped = torch.tensor([[[0.3, 0.3, 0.3]], [[0.6, 0.6, 0.6]]])  # errors 0.09 and 0.36
    w = torch.tensor([[1.0], [0.5]])
    both = L.photometric_consistency_loss(warped, target, w, torch.ones(2, 1))
    assert both.item() == pytest.approx(0.09 + 0.36)  # each neighbour's weighted mean, summed
    # within a neighbour, rays count by their weight W_{j->i}
    two = L.photometric_consistency_loss(torch.cat([warped, torch.zeros_like(warped)], 1), torch.zeros(2, 3),
                                         torch.tensor([[1.0, 3.0], [0.5, 0.5]]), torch.ones(2, 2))
    assert two.item() == pytest.approx(0.09 / 4 + 0.36 / 2)
    # the ablation's form: one weighted mean over both neighbours, (1 * 0.09 + 0.5 * 0.36) / 1.5
    assert L.photometric_consistency_loss(warped, target, w, torch.ones(2, 1), per_neighbour=False).item() == \
        pytest.approx(0.18)
    # the previous frame does not exist: only the next one counts
    assert L.photometric_consistency_loss(warped, target, w, torch.tensor([[0.0], [1.0]])).item() == \
        pytest.approx(0.36)


def test_flow_loss_known_flow():
    pixels = torch.tensor([[10.0, 20.0]])
    measured = torch.tensor([[[2.0, -1.0]], [[-3.0, 0.5]]])
    pred = torch.tensor([[[12.0, 19.0]], [[8.0, 20.0]]])  # exact for j=0; |-2 - (-3)| + |0 - 0.5| = 1.5 for j=1
    assert L.flow_loss(pred, pixels, measured, torch.ones(2, 1)).item() == pytest.approx(1.5 / 2)
    assert L.flow_loss(pred, pixels, measured, torch.tensor([[1.0], [0.0]])).item() == pytest.approx(0.0)


def test_depth_loss_scale_shift_invariant():
    disp = torch.tensor([0.1, 0.5, 0.25, 0.9])
    assert L.depth_loss(-(3.0 * disp + 7.0), disp).item() == pytest.approx(0.0, abs=1e-10)
    # -pred = [1, 2, 3] -> [-1.5, 0, 1.5]; prior [1, 2, 4] -> [-1, 0, 2]: ((0.5)^2 + 0 + (0.5)^2) / 3
    assert L.depth_loss(-torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 4.0])).item() == \
        pytest.approx(1 / 6)


def test_depth_loss_on_the_moving_rays():
    # normalised over all three rays as above ([-1.5, 0, 1.5] against [-1, 0, 2]), averaged over the `on` ones
    pred, prior = -torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 4.0])
    assert L.depth_loss_on(pred, prior, torch.tensor([False, False, True])).item() == pytest.approx(0.25)
    assert L.depth_loss_on(pred, prior, torch.tensor([True, True, False])).item() == pytest.approx(0.125)
    assert L.depth_loss_on(pred, prior, torch.tensor([False, False, False])).item() == 0.0


def test_prior_depth_in_the_renders_units_and_the_spread_about_it():
    # a render whose -z_ndc is 2 * disparity + 1 everywhere: the prior comes back as the render's own depth
    disp = torch.tensor([0.1, 0.4, 0.2, 0.9])
    assert torch.allclose(L.prior_ndc_depth(-(2 * disp + 1), disp), -(2 * disp + 1), atol=1e-6)
    # two rays, two samples at s = 0.2 / 0.6: weights (0.5, 0.5) about 0.2 -> 0.5 * 0.4; (0, 1) about 0.6 -> 0
    w, s = torch.tensor([[0.5, 0.5], [0.0, 1.0]]), torch.tensor([[0.2, 0.6], [0.2, 0.6]])
    assert L.depth_spread_loss(w, s, torch.tensor([0.2, 0.6])).item() == pytest.approx((0.2 + 0.0) / 2)


def test_cycle_loss():
    f = torch.tensor([0.1, 0.0, 0.0]).expand(2, 1, 2, 3)
    assert L.cycle_loss(f, -f, torch.zeros(2, 1, 2), torch.ones(2, 1)).item() == pytest.approx(0.0)
    # back-flow zero: error 0.1 everywhere, weights (1 - p) = 0.5 normalised away
    assert L.cycle_loss(f, torch.zeros_like(f), torch.full((2, 1, 2), 0.5), torch.ones(2, 1)).item() == \
        pytest.approx(0.1)
    # an occluded sample (p = 1) does not count
    p = torch.tensor([[[1.0, 0.0]], [[1.0, 0.0]]])
    err = torch.stack([torch.tensor([[[5.0, 0, 0], [0.1, 0, 0]]])] * 2)
    assert L.cycle_loss(err, torch.zeros_like(err), p, torch.ones(2, 1)).item() == pytest.approx(0.1)


def test_canonical_consistency_loss():
    c = torch.tensor([[[0.1, 0.2, 0.3], [0.5, 0.5, 0.5]]])  # [R=1, S=2, 3]
    warped = torch.stack([c, c + torch.tensor([0.1, 0.0, -0.2])])  # j=0 meets exactly, j=1 is 0.3 off (L1)
    w = torch.tensor([[0.25, 0.75]])
    ok = torch.ones(2, 1)
    assert L.canonical_consistency_loss(c, warped, w, torch.zeros(2, 1, 2), ok).item() == pytest.approx(0.3 / 2)
    # a sample occluded in j (p = 1) has no partner there; weights normalise
    p = torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]]])
    assert L.canonical_consistency_loss(c, warped, w, p, ok).item() == pytest.approx(0.75 * 0.3 / 1.75)
    # the frame j does not exist at the clip's end
    assert L.canonical_consistency_loss(c, warped, w, torch.zeros(2, 1, 2), torch.tensor([[1.0], [0.0]])).item() == 0


def test_nsff_regularisers():
    p = torch.tensor([[[0.2, 0.4]], [[0.6, 0.0]]])
    assert L.disocclusion_reg(p, torch.ones(2, 1)).item() == pytest.approx(0.3)
    fwd = torch.tensor([[[1.0, 0, 0], [0.0, 0.0, 0.0], [0.0, 0.5, 0.0]]])
    bwd = torch.tensor([[[-0.5, 0, 0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    assert L.min_flow_reg(fwd, bwd).item() == pytest.approx((1 + 0 + 0.5) / 3 + 0.5 / 3)
    # spatial: consecutive differences of fwd 1.0 then 0.5, of bwd 0.5 then 0 (keep = 1 keeps all samples)
    assert L.spatial_smooth_reg(fwd, bwd, keep=1.0).item() == pytest.approx(0.75 + 0.25)
    # temporal: |f_fwd + f_bwd|^2 = 0.25, 0, 0.25
    assert L.temporal_smooth_reg(fwd, bwd).item() == pytest.approx(0.5 / 3)
    assert L.blend_entropy_reg(torch.tensor([0.5, 1.0])).item() == pytest.approx(0.5 * math.log(2) / 2)


def test_kernel_alignment_loss():
    q0 = torch.tensor([[0.5, -0.5], [0.0, 1.0]])
    o0 = torch.tensor([[0.01, 0.0], [0.0, -0.03]])
    assert L.kernel_alignment_loss(q0, o0, 10.0).item() == pytest.approx(0.5 + 10 * 0.01)


def test_dynamic_suppression_thresholds_on_flow():
    alpha = torch.tensor([[0.3, 0.6]], requires_grad=True)
    fwd = torch.tensor([[[0.001, 0.0, 0.0], [0.5, 0.0, 0.0]]])
    bwd = torch.tensor([[[0.0, 0.002, 0.0], [0.0, 0.0, 0.0]]])
    loss = L.dynamic_suppression_loss(alpha, fwd, bwd, threshold=0.01)
    assert loss.item() == pytest.approx(0.3 / 2)
    loss.backward()
    assert torch.allclose(alpha.grad, torch.tensor([[0.5, 0.0]]))  # only the static-looking sample
    # the larger of the two flows decides: a backward flow above threshold makes the sample dynamic
    bwd2 = torch.tensor([[[0.0, 0.02, 0.0], [0.0, 0.0, 0.0]]])
    assert L.dynamic_suppression_loss(alpha, fwd, bwd2, 0.01).item() == pytest.approx(0.0)


def test_window_sum_spans_a_depth_not_a_count_of_samples():
    w = torch.tensor([[1.0, 2, 3, 4, 5]])
    even = torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.5]])
    assert torch.allclose(L.window_sum(w, even, 0.1001), torch.tensor([[3.0, 6, 9, 12, 9]]))
    assert torch.allclose(L.window_sum(w, even, 0.0), w)
    assert torch.allclose(L.window_sum(w, even, 1.0), torch.full((1, 5), 15.0))
    # samples crowded near 0.5: the same window takes in more of them there
    crowded = torch.tensor([[0.1, 0.45, 0.5, 0.52, 0.9]])
    assert torch.allclose(L.window_sum(w, crowded, 0.06), torch.tensor([[1.0, 5, 9, 7, 5]]))


def test_the_ds_window_in_samples_is_a_count_of_samples():
    from nsff_core.config import LossConfig
    from nsff_core.objective import ds_window

    s = torch.tensor([[0.1, 0.11, 0.5, 0.9]])
    assert ds_window(s, LossConfig())[0] is s and ds_window(s, LossConfig())[1] == 12 / 128
    idx, eps = ds_window(s, LossConfig(ds_window_unit="samples"))  # 12/128 of 4 samples rounds to 0: at least 1
    assert idx.tolist() == [[0, 1, 2, 3]] and eps == 1.0
    assert ds_window(torch.zeros(1, 32), LossConfig(ds_window_unit="samples"))[1] == 3.0  # round(3.0)
    w = torch.tensor([[1.0, 2, 3, 4]])
    assert torch.allclose(L.window_sum(w, idx, eps), torch.tensor([[3.0, 6, 9, 7]]))


def test_depth_order_loss_only_where_a_mover_lies_behind_the_background():
    s = torch.tensor([[0.2, 0.4, 0.6]]).expand(3, 3)
    static = torch.tensor([[0.0, 0.8, 0.0]]).expand(3, 3)  # the background at 0.4 on every ray
    dynamic = torch.tensor([[0.0, 0.0, 0.5],  # behind it by 0.2 (half opaque: its own mean depth counts)
                            [0.9, 0.0, 0.0],  # in front: no penalty
                            [0.0, 0.0, 1.0]]).requires_grad_()  # behind, but outside the motion mask
    moving = torch.tensor([True, True, False])
    static = static.clone().requires_grad_()
    loss = L.depth_order_loss(dynamic, static, s, moving)
    assert loss.item() == pytest.approx(0.2 / 2)
    loss.backward()
    assert static.grad is None  # the background is the target: the mover moves, not the wall
    assert dynamic.grad[1:].abs().max() == 0 and dynamic.grad[0].abs().max() > 0
    # moving the behind ray's weight forward lowers it: d/dw_k of sum w s / sum w at w = (0, 0, 0.5)
    assert torch.allclose(dynamic.grad[0], torch.tensor([0.2 - 0.6, 0.4 - 0.6, 0.0]) / 0.5 / 2, atol=1e-6)


def test_dynamic_static_cross_entropy():
    w_dy = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    s = torch.tensor([[0.1, 0.2, 0.3, 0.4]])
    far = torch.tensor([[0.0, 0.0, 0.0, 0.5]])  # static peak 0.2 behind the dynamic one: outside eps = 0.15
    assert L.dynamic_static_cross_entropy(w_dy, far, s, 0.15).item() == pytest.approx(0.0, abs=1e-5)
    near = torch.tensor([[0.0, 0.0, 0.5, 0.0]])  # inside the window: -1 * log(1 - 0.5)
    assert L.dynamic_static_cross_entropy(w_dy, near, s, 0.15).item() == pytest.approx(math.log(2), abs=1e-5)
    assert L.dynamic_static_cross_entropy(w_dy, near, s, 0.15).item() >= 0


def test_data_decay():
    assert data_decay(0, 1000) == 1.0
    assert data_decay(999, 1000) == 1.0
    assert data_decay(1000, 1000) == pytest.approx(0.1)
    assert data_decay(2500, 1000) == pytest.approx(0.01)


def test_dynamic_color_loss_share_weighting():
    pred, target = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0]]), torch.tensor([[0.2, 0.2, 0.2], [0.0, 0.0, 0.3]])
    assert L.dynamic_color_loss(pred, target).item() == pytest.approx((0.09 + 0.03) / 2)
    # a pixel with no dynamic share does not count at all
    assert L.dynamic_color_loss(pred, target, torch.tensor([1.0, 0.0])).item() == pytest.approx(0.09)
    assert L.dynamic_color_loss(pred, target, torch.tensor([0.25, 0.75])).item() == \
        pytest.approx(0.25 * 0.09 + 0.75 * 0.03)


def test_static_color_loss_leaves_moving_pixels_out():
    pred = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    target = torch.tensor([[0.2, 0.2, 0.2], [0.0, 0.0, 0.3], [0.0, 0.0, 0.0]])  # errors 0.09, 0.03, 1
    moving = torch.tensor([False, False, True])
    assert L.static_color_loss(pred, target, moving).item() == pytest.approx((0.09 + 0.03) / 2)
    # a frame all in motion gives no static supervision (not a division by zero)
    assert L.static_color_loss(pred, target, torch.ones(3, dtype=torch.bool)).item() == 0.0


def test_plane_tv_by_hand():
    # one 1-channel 2x3 plane [[0, 1, 3], [2, 2, 2]]: row differences 2, 1, -1 (mean of squares 2);
    # column differences 1, 2, 0, 0 (mean of squares 5/4); TV = 2 (2 + 5/4)
    p = torch.tensor([[[[0.0, 1.0, 3.0], [2.0, 2.0, 2.0]]]])
    assert L.plane_tv(p).item() == pytest.approx(2 * (2 + 1.25))
    assert L.plane_tv(torch.full((3, 4, 5, 5), 0.7)).item() == 0.0


def test_plane_time_smoothness_by_hand():
    # time along rows: values 0, 1, 4, 9 (t^2) have second differences 2, 2; linear motion costs nothing
    t = torch.tensor([0.0, 1.0, 4.0, 9.0])[:, None].expand(4, 2)[None, None]
    assert L.plane_time_smoothness(t).item() == pytest.approx(4.0)
    lin = (torch.arange(5.0)[:, None] * torch.tensor([0.3, -1.0]))[None, None]
    assert L.plane_time_smoothness(lin).item() == pytest.approx(0.0, abs=1e-12)


def test_plane_l1_time_by_hand():
    assert L.plane_l1_time(torch.tensor([[[[1.0, 0.5], [1.5, 1.0]]]])).item() == pytest.approx(0.25)


def test_proposal_loss_by_hand():
    # weights 0.5, 0.3 under bounds 0.2, 0.4: only the first is unbounded, by 0.3: 0.09 / 0.5
    w = torch.tensor([[0.5, 0.3]], requires_grad=True)
    bound = torch.tensor([[0.2, 0.4]], requires_grad=True)
    loss = L.proposal_loss(w, bound)
    assert loss.item() == pytest.approx(0.09 / 0.5)
    loss.backward()
    assert w.grad is None  # the model's weights are the target, not trained by it
    assert torch.allclose(bound.grad, torch.tensor([[-2 * 0.3 / 0.5, 0.0]]))
    assert L.proposal_loss(torch.tensor([[0.2, 0.1]]), torch.tensor([[0.2, 0.5]])).item() == 0.0
