"""Volume rendering: the compositing equations of NSFF (design note section 2), in one place.

All functions are pure and batched over rays: R rays, S samples per ray.
"""
from __future__ import annotations

import torch

FAR_DELTA = 1e10  # the last sample's interval: it absorbs whatever light is left


def sample_deltas(s: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """delta_k = (s_{k+1} - s_k) |d|, the last one 1e10.  s: [R, S] ray parameters; d: [R, 3] -> [R, S]."""
    delta = torch.cat([s[:, 1:] - s[:, :-1], torch.full_like(s[:, :1], FAR_DELTA)], -1)
    return delta * d.norm(dim=-1, keepdim=True)


def alpha_from_density(sigma: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """alpha = 1 - exp(-sigma delta).  [R, S] -> [R, S]."""
    return 1.0 - torch.exp(-sigma * delta)


def transmittance(alpha: torch.Tensor) -> torch.Tensor:
    """T_k = prod_{j<k} (1 - alpha_j) (exclusive).  alpha: [R, S] -> [R, S]."""
    ones = torch.ones_like(alpha[:, :1])
    return torch.cumprod(torch.cat([ones, 1.0 - alpha[:, :-1] + 1e-10], -1), -1)


def composite(alpha: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ordinary front-to-back compositing of one field.

    alpha: [R, S]; values: [R, S, C] -> (sum_k T_k alpha_k values_k: [R, C], weights T_k alpha_k: [R, S]).
    """
    w = transmittance(alpha) * alpha
    return (w[..., None] * values).sum(-2), w


def blended_alphas(alpha_static: torch.Tensor, alpha_dynamic: torch.Tensor, blend: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """NSFF's blending of the two fields' opacities: (a_st = alpha_static (1 - v), a_dy = alpha_dynamic v)."""
    return alpha_static * (1.0 - blend), alpha_dynamic * blend


def blended_weights(alpha_static: torch.Tensor, alpha_dynamic: torch.Tensor, blend: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """NSFF's blended compositing weights (design note section 2).

    a_dy = alpha_dynamic v, a_st = alpha_static (1 - v), T_k = prod_{j<k} (1 - a_dy,j)(1 - a_st,j);
    returns (W^s_k = T_k a_st,k, W^d_k = T_k a_dy,k), each [R, S]. All inputs [R, S].
    """
    a_st, a_dy = blended_alphas(alpha_static, alpha_dynamic, blend)
    T = transmittance(1.0 - (1.0 - a_st) * (1.0 - a_dy))
    return T * a_st, T * a_dy


def blended_composite(alpha_static, rgb_static, alpha_dynamic, rgb_dynamic, blend
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """C = sum_k T_k (a_dy c_dy + a_st c_st).  alphas, blend: [R, S]; rgbs: [R, S, 3].

    Returns (C: [R, 3], W^s: [R, S], W^d: [R, S]).
    """
    w_st, w_dy = blended_weights(alpha_static, alpha_dynamic, blend)
    rgb = (w_st[..., None] * rgb_static + w_dy[..., None] * rgb_dynamic).sum(-2)
    return rgb, w_st, w_dy


def sample_terms(mode: str, alpha_static=None, rgb_static=None, alpha_dynamic=None, rgb_dynamic=None, blend=None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What each sample adds to a render of `mode`, for compositing a ray piece by piece (early termination).

    full:    opacity 1 - (1 - a_st)(1 - a_dy), emission a_st c_st + a_dy c_dy, depth weight a_st + a_dy, with
             a_st = alpha_static (1 - v), a_dy = alpha_dynamic v (as blended_composite);
    static:  alpha_static, alpha_static c_st, alpha_static (as composite of the static field alone);
    dynamic: alpha_dynamic, alpha_dynamic c_dy, alpha_dynamic.
    Inputs [R, S] (alphas, blend) and [R, S, 3] (rgbs); the ones a mode does not use may be None.
    Returns (opacity [R, S], emission [R, S, 3], depth weight [R, S]); a sample's contribution is T_k times each.
    """
    if mode == "static":
        return alpha_static, alpha_static[..., None] * rgb_static, alpha_static
    if mode == "dynamic":
        return alpha_dynamic, alpha_dynamic[..., None] * rgb_dynamic, alpha_dynamic
    a_st, a_dy = blended_alphas(alpha_static, alpha_dynamic, blend)
    return (1.0 - (1.0 - a_st) * (1.0 - a_dy), a_st[..., None] * rgb_static + a_dy[..., None] * rgb_dynamic,
            a_st + a_dy)


def composite_piece(T_in: torch.Tensor, opacity: torch.Tensor, emission: torch.Tensor, depth_weight: torch.Tensor,
                    s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Front-to-back compositing of consecutive samples of rays that reach them with transmittance T_in: [R].

    opacity, depth_weight, s: [R, G]; emission: [R, G, 3]. With T_k = T_in prod_{j<k} (1 - opacity_j) returns
    (sum_k T_k emission_k: [R, 3], sum_k T_k depth_weight_k s_k: [R], T after the piece: [R]). Summed over the
    pieces of a ray (each starting from the last one's T) this is the one-pass composite, the same 1e-10 guard
    against a zero transmittance included.
    """
    T, T_out = piece_transmittance(T_in, opacity)
    rgb = (T[..., None] * emission).sum(-2)
    depth = (T * depth_weight * s).sum(-1)
    return rgb, depth, T_out


def piece_transmittance(T_in: torch.Tensor, opacity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """T_k = T_in prod_{j<k} (1 - opacity_j) of consecutive samples of rays reached with T_in: [R]; opacity
    [R, G] -> (T_k [R, G], the transmittance after the piece [R], with `transmittance`'s 1e-10 guard)."""
    T = T_in[:, None] * transmittance(opacity)
    return T, T[:, -1] * (1.0 - opacity[:, -1] + 1e-10)


def weight_spread(weights: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """How thick a render's weight lies along each ray: sqrt(sum w (s - s_mean)^2 / sum w), s_mean its
    opacity-normalised depth. weights, s: [R, S] -> [R] (0 for a ray without weight)."""
    mean = opacity_normalised(weights, s)
    return opacity_normalised(weights, (s - mean[:, None]) ** 2).clamp_min(0).sqrt()


def surface_depth(weights: torch.Tensor, s: torch.Tensor, band: float) -> torch.Tensor:
    """Where a render's surface lies along each ray: the weighted mean of s over the samples within `band` of
    the weighted median sample (the first whose cumulative weight reaches half the ray's). Where a ray's weight
    splits between two surfaces (a depth edge) this is one of them, not the expected depth in the air between.

    weights, s: [R, S] -> [R] (a ray without weight gives its first sample's s)."""
    c = weights.cumsum(-1)
    k = (c < 0.5 * c[:, -1:]).sum(-1, keepdim=True).clamp(max=s.shape[-1] - 1)
    s_median = s.gather(-1, k)
    w = weights * ((s - s_median).abs() <= band)
    total = w.sum(-1)
    return torch.where(total > 0, (w * s).sum(-1) / total.clamp_min(1e-12), s_median[:, 0])


def expected_value(weights: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """sum_k w_k values_k: weights [R, S], values [R, S] or [R, S, C] -> [R] or [R, C] (depth, points, flow)."""
    if values.dim() == weights.dim():
        return (weights * values).sum(-1)
    return (weights[..., None] * values).sum(-2)


def opacity_normalised(weights: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """sum_k w_k values_k / sum_k w_k: where along the ray a render's weight lies (depth, point), whatever its
    opacity. weights [R, S], values [R, S] or [R, S, C] -> [R] or [R, C] (a ray without weight gives 0)."""
    opacity = weights.sum(-1)
    return expected_value(weights, values) / (opacity if values.dim() == weights.dim() else opacity[..., None]
                                              ).clamp_min(1e-6)


def disocclusion_weight(weights_warped: torch.Tensor, disocc: torch.Tensor) -> torch.Tensor:
    """W_{j->i} = sum_k sg(w~_k) (1 - p_{i->j}(x_k)): how much of the ray the warp from frame j can explain,
    with w~ the compositing weights of the warped render C_{j->i} (official NSFF's `compute_2d_prob`).

    weights_warped: [..., R, S] (gradient stopped); disocc: [..., R, S] p_{i->j} -> [..., R].
    """
    return (weights_warped.detach() * (1.0 - disocc)).sum(-1)


def warped_composite(alpha_warped: torch.Tensor, rgb_warped: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """C_{j->i}: the dynamic field queried at (x_k + f_{i->j}(x_k), t_j), composited with the original ray's
    intervals (alpha computed from them by the caller).  alpha: [R, S]; rgb: [R, S, 3] -> (C_{j->i} [R, 3],
    its compositing weights w~ [R, S], which `disocclusion_weight` takes)."""
    return composite(alpha_warped, rgb_warped)


def ray_points_to_pixels(weights: torch.Tensor, points: torch.Tensor, project_fn) -> torch.Tensor:
    """The 2D position a ray's content moves to: X = sum_k w_k x_k (NDC), projected by `project_fn`.

    weights: [R, S] dynamic-only weights; points: [R, S, 3] NDC points at the neighbour time (x_k + f_k);
    project_fn: NDC [R, 3] -> pixels [R, 2]. Returns [R, 2].
    """
    return project_fn(expected_value(weights, points))


def splat_to_layers(buffer: torch.Tensor, pixels: torch.Tensor, layer: torch.Tensor, alpha: torch.Tensor,
                    values: torch.Tensor, width: int, static: bool) -> None:
    """Splat M samples into depth-ordered image layers (fractional-time rendering, design note §6).

    buffer: [L, H*W, C + 2] accumulated in place: premultiplied colour (C), static opacity, dynamic opacity;
    pixels: [M, 2] continuous coords (centres at col + 0.5) in the target view; layer: [M] the sample's
    depth layer (for even samples in NDC its index k along the ray: one depth for every ray); alpha: [M];
    values: [M, C]; static: whether these are static-field samples. Each sample spreads over its 4 nearest
    pixel centres with bilinear weights b, adding b alpha values and b alpha there.
    """
    L, HW, _ = buffer.shape
    height = HW // width
    x, y = pixels[:, 0] - 0.5, pixels[:, 1] - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    C = values.shape[-1]
    for dx, dy, b in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        cx, cy = x0.long() + dx, y0.long() + dy
        ok = (cx >= 0) & (cx < width) & (cy >= 0) & (cy < height) & (b > 1e-6)
        a = (b * alpha)[ok]
        row = torch.zeros(a.shape[0], C + 2, dtype=buffer.dtype, device=buffer.device)
        row[:, :C] = a[:, None] * values[ok]
        row[:, C if static else C + 1] = a
        buffer.index_put_((layer[ok], cy[ok] * width + cx[ok]), row, accumulate=True)


def composite_layers(buffer: torch.Tensor, width: int, mix: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite splatted layers front to back with NSFF's blended rule (design note §2):
    T_k = prod_{j<k} (1 - A^st_j)(1 - A^dy_j), out = sum_k T_k P_k, where P_k is layer k's premultiplied
    colour; with every sample on its own pixel this is exactly `blended_composite`.

    buffer: [L, H*W, C + 2] from `splat_to_layers`, or [F, L, H*W, C + 2] the layers of F frames with `mix` [F]
    (summing to 1): then each layer is the frames' mix, P_k = sum_f m_f P_fk and 1 - A_k = sum_f m_f (1 - A^st_fk)
    (1 - A^dy_fk), composited with one transmittance (official NSFF's fractional time, `render_slowmo_bt`: what
    is opaque in either frame occludes both, not two images cross-faded) -> (image [H, W, C], opacity [H, W])."""
    if mix is None:
        buffer, mix = buffer[None], buffer.new_ones(1)
    F, L, HW, C2 = buffer.shape
    a_st, a_dy = buffer[..., -2], buffer[..., -1]
    total = a_st + a_dy
    # overlapping splats can add up past 1: scale the layer back to full opacity
    scale = torch.where(total > 1, 1 / total.clamp_min(1e-12), torch.ones_like(total))
    a_st, a_dy = a_st * scale, a_dy * scale
    m = mix.to(buffer).view(F, 1, 1)
    premult = (m[..., None] * buffer[..., :-2] * scale[..., None]).sum(0)
    keep = (m * (1 - a_st) * (1 - a_dy)).sum(0)
    T = torch.cumprod(torch.cat([torch.ones_like(keep[:1]), keep[:-1] + 1e-10], 0), 0)
    image = (T[..., None] * premult).sum(0)
    acc = (T * (m * (a_st + a_dy)).sum(0)).sum(0)
    return image.reshape(HW // width, width, C2 - 2), acc.reshape(HW // width, width)
