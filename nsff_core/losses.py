"""The loss terms of NSFF-RFCT, eq. 17 of the paper, and NSFF's regularisers (design note section 3).

    L = L_cb + L_pho + b1 L_data + b2 L_ali + b3 L_dy + b4 L_Ds   [+ NSFF regularisers]
                                                                  [+ the fast presets' static and grid terms]

Each term is one pure function; `objective.py` weighs and sums them. Shapes: R rays, S samples per ray.
"""
from __future__ import annotations

import torch

from nsff_core import rendering as vr


def weighted_mean(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """sum(w x) / max(sum(w), 1e-8) with w broadcast to x."""
    w = w.expand_as(x)
    return (w * x).sum() / w.sum().clamp_min(1e-8)


def color_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_cb (eq. 7-8): MSE between the (blur-composited) blended colour and the observed colour.  [R, 3]."""
    return ((pred - target) ** 2).mean()


def dynamic_color_loss(pred: torch.Tensor, target: torch.Tensor, share: torch.Tensor | None = None) -> torch.Tensor:
    """Official NSFF's part of L_pho: MSE of the dynamic-only render against the observed colour, optionally
    weighted per ray by its dynamic share (so the dynamic field need not explain static pixels).

    pred, target: [R, 3]; share: [R] (e.g. sum_k W^d_k, gradient stopped) or None for a plain MSE."""
    err = ((pred - target) ** 2).mean(-1)
    return err.mean() if share is None else weighted_mean(err, share)


def static_color_loss(pred: torch.Tensor, target: torch.Tensor, moving: torch.Tensor) -> torch.Tensor:
    """Not in eq. 17: MSE of the static-only render against the observed colour on the pixels outside the
    motion mask (as Gao et al. 2021 train their static field), so static content is learnt by the static
    field rather than by the faster-learning dynamic one.

    pred, target: [R, 3]; moving: [R] bool, the motion mask (those pixels are left out)."""
    return weighted_mean(((pred - target) ** 2).mean(-1), (~moving).to(pred.dtype))


def photometric_consistency_loss(warped: torch.Tensor, target: torch.Tensor, disocc_weight: torch.Tensor,
                                 valid: torch.Tensor, per_neighbour: bool = True) -> torch.Tensor:
    """L_pho (eq. 1-2): sum over neighbours j of W_{j->i} |C_{j->i} - C_i|^2, as official NSFF sums its two
    terms: each neighbour's weighted mean over the rays, then the sum over neighbours (`per_neighbour` False:
    one weighted mean over both, for the ablation).

    warped: [J, R, 3] colours rendered from neighbour j's warped samples; target: [R, 3];
    disocc_weight: [J, R] W_{j->i}; valid: [J, R] 1 where neighbour j exists (0 at the clip's ends).
    Each mean is normalised by its total weight, so occluded rays don't shrink the loss.
    """
    err = ((warped - target[None]) ** 2).mean(-1)  # [J, R]
    if not per_neighbour:
        return weighted_mean(err, disocc_weight * valid)
    return sum(weighted_mean(e, w) for e, w in zip(err, disocc_weight * valid))


def flow_loss(pred_pixels: torch.Tensor, pixels: torch.Tensor, measured_flow: torch.Tensor,
              valid: torch.Tensor) -> torch.Tensor:
    """L_geo (eq. 4-5): L1 between the ray's projected scene flow and the measured optical flow, in pixels.

    pred_pixels: [J, R, 2] where the ray's content lands in neighbour j; pixels: [R, 2] the ray's pixel;
    measured_flow: [J, R, 2]; valid: [J, R] forward-backward consistency (and neighbour existence).
    """
    err = (pred_pixels - pixels[None] - measured_flow).abs().sum(-1)
    return weighted_mean(err, valid)


def _normalize_depth(d: torch.Tensor) -> torch.Tensor:
    """Scale-and-shift normalisation: subtract the median, divide by the mean absolute deviation."""
    d = d - d.median()
    return d / d.abs().mean().clamp_min(1e-8)


def depth_loss(pred_ndc_depth: torch.Tensor, prior_disparity: torch.Tensor) -> torch.Tensor:
    """L_z (eq. 6): scale-and-shift-invariant MSE between -z_ndc of the render and the prior disparity.

    -z_ndc = 2 n / |Z| - 1 is affine in disparity, so after normalisation (median / mean absolute deviation,
    on both) the two agree exactly for correct geometry.  pred_ndc_depth, prior_disparity: [R].
    """
    return ((_normalize_depth(-pred_ndc_depth) - _normalize_depth(prior_disparity)) ** 2).mean()


def prior_ndc_depth(pred_ndc_depth: torch.Tensor, prior_disparity: torch.Tensor) -> torch.Tensor:
    """The prior's disparity [R] in the render's NDC depth [R]: L_z's normalisation of the prior undone with the
    render's own median and mean absolute deviation (the scale and shift eq. 6 leaves free), detached."""
    neg = -pred_ndc_depth.detach()
    med = neg.median()
    return -(_normalize_depth(prior_disparity) * (neg - med).abs().mean() + med)


def depth_spread_loss(weights: torch.Tensor, s: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """How far a ray's weight lies from its prior depth: mean_r sum_k w_rk |s_rk - target_r| (an L1 form of
    DS-NeRF's ray-termination loss, Deng et al. 2022). L_z compares the expected depth only, which a weight
    smeared in front of and behind the surface meets as well as one on it. weights, s: [R, S]; target: [R]."""
    return (weights * (s - target[:, None]).abs()).sum(-1).mean()


def depth_loss_on(pred_ndc_depth: torch.Tensor, prior_disparity: torch.Tensor, on: torch.Tensor) -> torch.Tensor:
    """L_z's residual (eq. 6, normalised over all the rays given) averaged over the rays `on` alone [R] bool: the
    moving subject is a few percent of a batch, where L_z's mean over every ray barely pulls its depth."""
    if not bool(on.any()):
        return pred_ndc_depth.sum() * 0.0
    err = (_normalize_depth(-pred_ndc_depth) - _normalize_depth(prior_disparity)) ** 2
    return err[on].mean()


def cycle_loss(flow_ij: torch.Tensor, flow_ji_warped: torch.Tensor, disocc_ij: torch.Tensor,
               valid: torch.Tensor) -> torch.Tensor:
    """L_cyc (eq. 3): |f_{i->j}(x) + f_{j->i}(x + f_{i->j}(x))|_1 weighted by (1 - p_{i->j}(x)).

    flow_ij: [J, R, S, 3]; flow_ji_warped: [J, R, S, 3] the back-flow returned at the warped points;
    disocc_ij: [J, R, S]; valid: [J, R]. NSFF only: the paper drops it with the blur kernel.
    """
    err = (flow_ij + flow_ji_warped).abs().sum(-1)
    return weighted_mean(err, (1.0 - disocc_ij) * valid[..., None])


def canonical_consistency_loss(canonical: torch.Tensor, canonical_warped: torch.Tensor, weights: torch.Tensor,
                               disocc: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Not in eq. 17, for deformed dynamic fields: a point and where its scene flow takes it in frame j must be
    the same point of the canonical space, |x_c(x + f_{i->j}(x), t_j) - x_c(x, t_i)|_1, so the deformation
    follows the flows (which L_geo ties to the measured optical flow) and every frame's view of a moving
    surface lands on one canonical surface. Weighted by the dynamic-only compositing weights (gradient stopped:
    the surface, not empty space) times (1 - p_{i->j}) (what is occluded in j has no partner there).

    canonical: [R, S, 3]; canonical_warped: [J, R, S, 3]; weights: [R, S]; disocc: [J, R, S]; valid: [J, R]."""
    err = (canonical_warped - canonical[None]).abs().sum(-1)  # [J, R, S]
    return weighted_mean(err, weights.detach()[None] * (1.0 - disocc) * valid[..., None])


def depth_order_loss(w_dynamic: torch.Tensor, w_static: torch.Tensor, s: torch.Tensor, moving: torch.Tensor
                     ) -> torch.Tensor:
    """Not in eq. 17: a mover that is seen occludes the static scene behind it, so at a motion-mask pixel the
    dynamic-only render cannot lie behind the static-only one. One moving camera cannot tell a mover's depth
    from its motion (a subject the camera follows looks like a far static point), and without a learnt depth
    prior nothing else forbids the far answer, which other views then hide behind the background (the skate
    clip, docs/subject.md). Hinge on the opacity-normalised NDC depths, the static one a stop-gradient target:
        L = sum_r m_r max(0, s_dy,r - sg(s_st,r)) / sum_r m_r,   s_x,r = sum_k w_x,k s_k / sum_k w_x,k.

    w_dynamic, w_static: [R, S] the dynamic-only and static-only compositing weights; s: [R, S] sample depths
    (NDC); moving: [R] bool, the motion mask."""
    depth = vr.opacity_normalised
    behind = (depth(w_dynamic, s) - depth(w_static.detach(), s)).clamp_min(0)
    return weighted_mean(behind, moving.to(behind.dtype))


def disocclusion_reg(disocc: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """NSFF: mean |p| over neighbours, so occlusion is only claimed where the warp cannot explain a ray.

    disocc: [J, R, S]; valid: [J, R]."""
    return weighted_mean(disocc.abs(), valid[..., None])


def min_flow_reg(flow_fwd: torch.Tensor, flow_bwd: torch.Tensor) -> torch.Tensor:
    """NSFF minimal scene flow: mean L1 of the flows (scene flow is sparse).  [R, S, 3] each."""
    return flow_fwd.abs().sum(-1).mean() + flow_bwd.abs().sum(-1).mean()


def spatial_smooth_reg(flow_fwd: torch.Tensor, flow_bwd: torch.Tensor, keep: float = 0.95) -> torch.Tensor:
    """NSFF spatial smoothness: |f_k - f_{k+1}|_1 between neighbouring samples along the ray, on the nearest
    `keep` share of the samples (the far end of an NDC ray spans huge depths).  [R, S, 3] each."""
    n = max(int(flow_fwd.shape[1] * keep), 2)
    def tv(f):
        f = f[:, :n]
        return (f[:, 1:] - f[:, :-1]).abs().sum(-1).mean()
    return tv(flow_fwd) + tv(flow_bwd)


def temporal_smooth_reg(flow_fwd: torch.Tensor, flow_bwd: torch.Tensor) -> torch.Tensor:
    """NSFF temporal smoothness: |f_{i->i+1} - f_{i-1->i}|^2 with f_{i-1->i} = -f_{i->i-1} (constant velocity
    over three frames), i.e. the squared norm of f_fwd + f_bwd.  [R, S, 3] each."""
    return ((flow_fwd + flow_bwd) ** 2).sum(-1).mean()


def blend_entropy_reg(blend: torch.Tensor) -> torch.Tensor:
    """NSFF: mean(-v log v) of the blend weight, pushing v towards 0 or 1 (a point is static or dynamic)."""
    v = blend.clamp(1e-6, 1.0)
    return (-v * torch.log(v)).mean()


def kernel_alignment_loss(point_offset_0: torch.Tensor, origin_offset_0: torch.Tensor,
                          lambda_o: float) -> torch.Tensor:
    """L_ali (eq. 13): |q_0 - p| + lambda_o |dO_{q0}|, pinning kernel point 0 to the pixel centre so the sharp
    scene stays registered with the input.  point_offset_0: [R, 2] pixels; origin_offset_0: [R, 2]."""
    return point_offset_0.abs().mean() + lambda_o * origin_offset_0.abs().mean()


def dynamic_suppression_loss(alpha_dynamic: torch.Tensor, flow_fwd: torch.Tensor, flow_bwd: torch.Tensor,
                             threshold: float) -> torch.Tensor:
    """L_dy (eq. 14), flow-thresholded dynamic suppression: where the dynamic field's own scene flow is small,
    the point is static, so its dynamic opacity is penalised.

    |F| per sample = max(|f_prev|, |f_post|) (Euclidean, NDC units); the mask |F| <= threshold is computed
    with a stop-gradient. L_dy = (1/K) sum_masked alpha_dy over all K samples of the batch.
    alpha_dynamic: [R, S] the dynamic field's own opacity 1 - exp(-sigma_d delta); flows: [R, S, 3].
    """
    with torch.no_grad():
        mag = torch.maximum(flow_fwd.norm(dim=-1), flow_bwd.norm(dim=-1))
        static = (mag <= threshold).to(alpha_dynamic.dtype)
    return (static * alpha_dynamic).mean()


def window_sum(weights: torch.Tensor, s: torch.Tensor, eps: float) -> torch.Tensor:
    """W^D_i = sum_{|s_j - s_i| <= eps} W^d_j, a sliding window along the ray in NDC depth (not in samples, so
    it spans the same depth whatever the number or placement of the samples).

    weights: [R, S]; s: [R, S] the samples' NDC depths, increasing along each ray -> [R, S]."""
    c = torch.nn.functional.pad(torch.cumsum(weights, -1), (1, 0))  # c[k] = sum_{j < k}
    s = s.contiguous()
    lo = torch.searchsorted(s, s - eps, right=False)  # first j with s_j >= s_i - eps
    hi = torch.searchsorted(s, s + eps, right=True)  # first j with s_j > s_i + eps
    return c.gather(-1, hi) - c.gather(-1, lo)


def dynamic_static_cross_entropy(w_dynamic: torch.Tensor, w_static: torch.Tensor, s: torch.Tensor, eps: float
                                 ) -> torch.Tensor:
    """L_Ds (eq. 15-16), dynamic-static cross entropy: static weight near a dynamic peak is pushed to zero.

    The printed form sum_i W^D_i log W^s_i has no lower bound; this is the bounded form with the same
    minimum (no static mass within eps of dynamic mass):
        L_Ds = mean over rays of  -sum_i W^D_i log(1 - W^s_i + 1e-6),   W^D_i = sum_{|s_j-s_i|<=eps} W^d_j.
    w_dynamic, w_static: [R, S] blended compositing weights W^d, W^s; s: [R, S] sample depths (NDC); eps: the
    window's half-width in NDC depth (the paper's 12 of 128 samples over the ray: 12/128). W^D is a stop-gradient
    target: the loss moves static mass away from dynamic peaks, never the dynamic mass away from static surfaces.
    """
    WD = window_sum(w_dynamic.detach(), s.detach(), eps)
    return (-(WD * torch.log(1.0 - w_static + 1e-6)).sum(-1)).mean()


def proposal_loss(weights: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's L_prop (eq. 13), for the proposal sampler (not in eq. 17 of the paper): where the model's
    weight w_k exceeds the proposal's bound on its interval, sum_k max(0, w_k - bound_k)^2 / w_k, averaged over
    rays. Trains only the proposal: w is a stop-gradient target.

    weights: [R, S] the model's compositing weights; bound: [R, S] `sampling.outer_bound` of the proposal's
    histogram over the samples' intervals."""
    w = weights.detach()
    return ((w - bound).clamp_min(0).square() / (w + 1e-7)).sum(-1).mean()


# -- K-planes' grid regularisers (Fridovich-Keil et al. 2023, eq. 6-8), for the fast presets' plane encodings.
# They act on the planes' parameters, not on rays. planes: [G, F, rows, columns].

def plane_tv(planes: torch.Tensor) -> torch.Tensor:
    """K-planes eq. 6, total variation: the mean squared difference of neighbouring cells along the rows and
    along the columns, summed (x2, as K-planes). Keeps cells that few rays reach close to their neighbours."""
    rows = (planes[..., 1:, :] - planes[..., :-1, :]).square().mean()
    cols = (planes[..., :, 1:] - planes[..., :, :-1]).square().mean()
    return 2 * (rows + cols)


def plane_time_smoothness(planes: torch.Tensor) -> torch.Tensor:
    """K-planes eq. 7: the mean squared second difference along time (the rows of a space-time plane), so
    motion is smooth between frames."""
    d1 = planes[..., 1:, :] - planes[..., :-1, :]
    return (d1[..., 1:, :] - d1[..., :-1, :]).square().mean()


def plane_l1_time(planes: torch.Tensor) -> torch.Tensor:
    """K-planes eq. 8: mean |1 - p| of the space-time planes; 1 is 'no change in time' for the Hadamard
    product, so the dynamic field varies in time only where the data asks for it."""
    return (1 - planes).abs().mean()
