"""The proposal sampler's functions against numbers worked out by hand and brute-force counts."""
from __future__ import annotations

import math

import pytest
import torch

from nsff_core.config import PlaneConfig, ProposalConfig
from nsff_core.fields import ProposalField
from nsff_core.losses import proposal_loss
from nsff_core.sampling import bin_points, bin_weights, outer_bound, sample_histogram, sample_intervals


def test_bin_points_centres_and_jitter():
    edges, p = bin_points(2, 4, perturb=False)
    assert torch.allclose(edges[0], torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]))
    assert torch.allclose(p, torch.tensor([0.125, 0.375, 0.625, 0.875]).expand(2, 4))
    edges, p = bin_points(100, 4, perturb=True)
    assert ((p >= edges[:, :-1]) & (p <= edges[:, 1:])).all()
    assert p.std(0).min() > 0.03  # jittered, not the centres


def test_histogram_samples_by_hand():
    # all weight in bin [0.5, 0.75]; no padding: 4 quantile centres 1/8, 3/8, 5/8, 7/8 of that bin
    edges = torch.tensor([[0.0, 0.25, 0.5, 0.75, 1.0]])
    w = torch.tensor([[0.0, 0.0, 2.0, 0.0]])
    s = sample_histogram(edges, w, 4, perturb=False, padding=0.0)
    assert torch.allclose(s, torch.tensor([[0.53125, 0.59375, 0.65625, 0.71875]]))
    # half the weight in the first bin, half in the last: two samples in each, at their quantiles
    w = torch.tensor([[1.0, 0.0, 0.0, 1.0]])
    s = sample_histogram(edges, w, 4, perturb=False, padding=0.0)
    assert torch.allclose(s, torch.tensor([[0.0625, 0.1875, 0.8125, 0.9375]]))


def test_histogram_padding_and_uniform_weights():
    edges = torch.linspace(0, 1, 5)[None]
    # even weights: the inverse CDF is the identity, so the quantile centres come back
    s = sample_histogram(edges, torch.ones(1, 4), 8, perturb=False)
    assert torch.allclose(s, (torch.arange(8) + 0.5)[None] / 8, atol=1e-6)
    # padding 1 with all weight in one bin: half the probability is spread evenly (1/4 + 1/8 per bin, 1/8 ...)
    s = sample_histogram(edges, torch.tensor([[0.0, 0.0, 0.0, 1.0]]), 16, perturb=False, padding=1.0)
    assert int((s < 0.75).sum()) == 6  # 3 bins of 1/8 probability each: 6 of the 16 quantiles
    # perturbed samples are sorted, inside [0, 1], and distributed as the histogram says
    w = torch.tensor([[1.0, 3.0, 0.0, 4.0]]).expand(4000, 4)
    s = sample_histogram(edges.expand(4000, 5), w, 8, perturb=True, padding=0.0)
    assert (s[:, 1:] >= s[:, :-1]).all() and s.min() >= 0 and s.max() <= 1
    share = torch.stack([((s >= a) & (s < a + 0.25)).float().mean() for a in (0.0, 0.25, 0.5, 0.75)])
    assert torch.allclose(share, torch.tensor([1 / 8, 3 / 8, 0.0, 4 / 8]), atol=0.01)


def test_sample_intervals():
    assert torch.allclose(sample_intervals(torch.tensor([[0.1, 0.4]])), torch.tensor([[0.1, 0.4, 1.0]]))


def _brute_bound(edges, w, q):
    out = torch.zeros(q.shape[0], q.shape[1] - 1)
    for r in range(q.shape[0]):
        for k in range(q.shape[1] - 1):
            a, b = q[r, k], q[r, k + 1]
            for j in range(w.shape[1]):
                if edges[r, j] < b and edges[r, j + 1] > a:
                    out[r, k] += w[r, j]
    return out


def test_outer_bound_by_hand():
    edges = torch.tensor([[0.0, 0.25, 0.5, 0.75, 1.0]])
    w = torch.tensor([[0.1, 0.2, 0.3, 0.4]])
    # [0.3, 0.6] overlaps bins 1 and 2; [0.6, 0.75] only bin 2 (bin 3 starts at its end); [0.75, 1] bin 3
    q = torch.tensor([[0.3, 0.6, 0.75, 1.0]])
    assert torch.allclose(outer_bound(edges, w, q), torch.tensor([[0.5, 0.3, 0.4]]))


def test_outer_bound_matches_a_brute_force_count():
    g = torch.Generator().manual_seed(0)
    edges = torch.linspace(0, 1, 9).expand(6, 9)
    w = torch.rand(6, 8, generator=g)
    q = torch.sort(torch.rand(6, 5, generator=g), -1).values
    q = torch.cat([q, torch.ones(6, 1)], -1)
    q[0, 1] = 0.5  # a query edge exactly on a bin edge
    q = torch.sort(q, -1).values
    assert torch.allclose(outer_bound(edges, w, q), _brute_bound(edges, w, q), atol=1e-6)


def test_outer_bound_is_differentiable_in_the_histogram():
    edges = torch.linspace(0, 1, 5)[None]
    w = torch.tensor([[0.1, 0.2, 0.3, 0.4]], requires_grad=True)
    outer_bound(edges, w, torch.tensor([[0.3, 0.6, 1.0]])).sum().backward()
    assert torch.allclose(w.grad, torch.tensor([[0.0, 1.0, 2.0, 1.0]]))  # bin 2 bounds both intervals


@pytest.mark.parametrize("n", [1, 3])
def test_histogram_samples_shape(n):
    s = sample_histogram(torch.linspace(0, 1, 5).expand(3, 5), torch.rand(3, 4), n, perturb=True)
    assert s.shape == (3, n)


def test_bin_weights_by_hand():
    # bins of 0.5 on rays of length 2: alpha 1 - exp(-ln 2 * 1) = 0.5 for the first; the last takes the rest
    edges = torch.tensor([[0.0, 0.5, 1.0]])
    w = bin_weights(torch.tensor([[math.log(2.0), 1e-3]]), edges, torch.tensor([[2.0]]))
    assert torch.allclose(w, torch.tensor([[0.5, 0.5]]), atol=1e-5)


def test_a_proposal_field_learns_to_bound_a_surface():
    """The proposal machinery alone: a ProposalField trained by L_prop against a surface at s = 0.6 (all the
    weight in one of 32 even intervals) comes to bound it, and its samples gather at the surface."""
    torch.manual_seed(0)
    field = ProposalField(ProposalConfig(bins=16, planes=PlaneConfig(features=4, scales=2, time_res=2)))
    opt = torch.optim.Adam(field.parameters(), lr=3e-2)
    R = 128
    o = torch.cat([torch.rand(R, 2) - 0.5, -torch.ones(R, 1)], -1)  # on the near plane, looking down +z
    d = torch.tensor([[0.0, 0.0, 2.0]]).expand(R, 3)
    q = torch.linspace(0, 1, 33).expand(R, 33)
    target = torch.zeros(R, 32)
    target[:, int(0.6 * 32)] = 1.0

    def step(perturb: bool):
        edges, p = bin_points(R, 16, perturb)
        w = bin_weights(field(o[:, None] + p[..., None] * d[:, None], torch.zeros(R, 16)), edges, d.norm(dim=-1,
                                                                                                  keepdim=True))
        return edges, w, proposal_loss(target, outer_bound(edges, w, q))

    first = float(step(False)[2].detach())
    for _ in range(150):
        loss = step(True)[2]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        edges, w, last = step(False)
        s = sample_histogram(edges, w, 8, perturb=False)
    assert float(last) < 0.1 * first, (first, float(last))
    near = ((s > 0.5625 - 0.07) & (s < 0.625 + 0.07)).float().mean()  # the surface's bin and its neighbours
    assert near > 0.75, s[:2]
