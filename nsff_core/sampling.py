"""Where along a ray the fields are sampled: stratified bins, and importance samples drawn from a proposal's
histogram (mip-NeRF 360's proposal sampling, Barron et al. 2022). Pure, shape-documented functions.

Every depth here is the NDC ray parameter s in [0, 1]. A histogram is B bins with edges [R, B + 1] and
weights [R, B]; point samples s_1 < ... < s_S stand for the intervals [s_k, s_{k+1}] (the last one
[s_S, 1]), as the renderer's deltas do (`rendering.sample_deltas`).
"""
from __future__ import annotations

import torch

from nsff_core import rendering as vr
from nsff_core.rays import stratified_depths


def bin_points(n_rays: int, n_bins: int, perturb: bool, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """B even bins over [0, 1]: (edges [R, B + 1], one point per bin [R, B], jittered within it when
    `perturb`, else the bin's centre)."""
    edges = torch.linspace(0.0, 1.0, n_bins + 1, device=device).expand(n_rays, n_bins + 1)
    return edges, stratified_depths(n_rays, n_bins, perturb, device=device)


def bin_weights(sigma: torch.Tensor, edges: torch.Tensor, ray_length: torch.Tensor) -> torch.Tensor:
    """A histogram's weights from the density at one point in each bin: each point stands for its whole bin,
    and the last bin takes whatever light is left, as the renderer's last sample does.

    sigma: [R, B]; edges: [R, B + 1]; ray_length: [R, 1] |d| of the NDC rays -> compositing weights [R, B]."""
    width = torch.cat([edges[:, 1:-1] - edges[:, :-2], torch.full_like(edges[:, :1], vr.FAR_DELTA)], -1)
    return vr.composite(vr.alpha_from_density(sigma, width * ray_length), sigma[..., None])[1]


def sample_histogram(edges: torch.Tensor, weights: torch.Tensor, n: int, perturb: bool, padding: float = 0.01
                     ) -> torch.Tensor:
    """n sorted samples [R, n] from the piecewise-constant density of a histogram, by inverse transform.

    edges: [R, B + 1]; weights: [R, B] (>= 0, any sum). `padding` / B is added to each bin's share of the
    (normalised) weight, so empty bins keep a little probability and the fields stay sampled there. The
    quantiles are stratified (one uniform draw in each of n equal slices of [0, 1]) when `perturb`, else the
    slices' centres, so a render draws the same samples every time. No gradient flows into the samples.
    """
    R, B = weights.shape
    with torch.no_grad():
        w = weights / weights.sum(-1, keepdim=True).clamp_min(1e-10) + padding / B
        cdf = torch.cat([torch.zeros_like(w[:, :1]), torch.cumsum(w, -1)], -1)
        cdf = cdf / cdf[:, -1:]
        jitter = torch.rand(R, n, device=edges.device) if perturb else torch.full((R, n), 0.5, device=edges.device)
        u = (torch.arange(n, device=edges.device) + jitter) / n
        hi = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(1, B)  # the bin k + 1 whose cdf passes u
        c_lo, c_hi = cdf.gather(1, hi - 1), cdf.gather(1, hi)
        e_lo, e_hi = edges.gather(1, hi - 1), edges.gather(1, hi)
        t = ((u - c_lo) / (c_hi - c_lo).clamp_min(1e-10)).clamp(0, 1)
        return e_lo + t * (e_hi - e_lo)


def sample_intervals(s: torch.Tensor) -> torch.Tensor:
    """The intervals the renderer gives point samples s: [R, S]: edges [R, S + 1] = s_1 .. s_S, 1."""
    return torch.cat([s, torch.ones_like(s[:, :1])], -1)


def outer_bound(edges: torch.Tensor, weights: torch.Tensor, query_edges: torch.Tensor) -> torch.Tensor:
    """The histogram's weight over every bin that overlaps each query interval (mip-NeRF 360 eq. 12's bound).

    edges: [R, B + 1], weights: [R, B] the histogram; query_edges: [R, N + 1] increasing. Returns [R, N]:
    for interval [a, b] the sum of weights of bins j with edge_j < b and edge_{j+1} > a.
    """
    B = weights.shape[-1]
    c = torch.cat([torch.zeros_like(weights[:, :1]), torch.cumsum(weights, -1)], -1)  # c[j] = sum of bins < j
    a, b = query_edges[:, :-1].contiguous(), query_edges[:, 1:].contiguous()
    first = (torch.searchsorted(edges.contiguous(), a, right=True) - 1).clamp(0, B - 1)  # the bin holding a
    last = (torch.searchsorted(edges.contiguous(), b, right=False) - 1).clamp(0, B - 1)  # the bin holding b
    return c.gather(1, last + 1) - c.gather(1, first)
