"""Grid encodings against independent computations: Instant-NGP's level series and hash, trilinear
interpolation done by hand, K-planes' bilinear lookups and Hadamard products in closed form."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from nsff_core.config import FieldConfig, HashConfig, PlaneConfig
from nsff_core.encodings import FramePlaneEncoding, HashEncoding, PlaneEncoding, hash_level_resolutions
from nsff_core.fields import DynamicField, StaticField


def test_level_resolutions_are_the_geometric_series():
    assert hash_level_resolutions(3, 4, 16) == [4, 8, 16]  # b = 2
    assert hash_level_resolutions(1, 16, 512) == [16]
    r = hash_level_resolutions(16, 16, 512)
    assert r[0] == 16 and r[-1] == 512 and all(a < b for a, b in itertools.pairwise(r))


def _numbered(enc: HashEncoding) -> HashEncoding:
    with torch.no_grad():  # row r of level l holds (1000 l + r, -r): lookups are readable
        rows = torch.arange(enc.size, dtype=torch.float32)
        for lvl in range(enc.levels):
            enc.table[lvl, :, 0] = 1000 * lvl + rows
            enc.table[lvl, :, 1] = -rows
    return enc


def test_hash_encoding_at_a_vertex_is_that_vertex_row():
    enc = _numbered(HashEncoding(levels=2, features=2, log2_size=10, min_res=4, max_res=8))  # 125 and 729 rows: dense
    i, j, k = 1, 3, 2  # vertex of the level-0 grid (resolution 4)
    x = torch.tensor([[i / 4, j / 4, k / 4]]) * 2 - 1
    out = enc(x)[0]
    row0 = i + 5 * (j + 5 * k)
    row1 = 2 * i + 9 * (2 * j + 9 * 2 * k)  # the same point is vertex (2i, 2j, 2k) at resolution 8
    assert out.tolist() == pytest.approx([row0, -row0, 1000 + row1, -row1])


def test_hash_encoding_interpolates_trilinearly():
    enc = _numbered(HashEncoding(levels=1, features=2, log2_size=10, min_res=4, max_res=4))
    rng = np.random.default_rng(0)
    u = rng.random((20, 3))
    out = enc(torch.tensor(u * 2 - 1, dtype=torch.float32)).detach().numpy()
    for p, got in zip(u, out, strict=True):
        pos = p * 4
        base = np.minimum(np.floor(pos), 3)
        f = pos - base
        want = 0.0
        for c in itertools.product((0, 1), repeat=3):
            v = base + c
            w = np.prod([f[a] if c[a] else 1 - f[a] for a in range(3)])
            want += w * (v[0] + 5 * (v[1] + 5 * v[2]))
        assert got[0] == pytest.approx(want, rel=1e-5)


def test_fine_levels_are_hashed_with_instant_ngp_primes():
    enc = _numbered(HashEncoding(levels=1, features=2, log2_size=6, min_res=32, max_res=32))  # 33^3 > 64 rows
    assert not enc.dense.any()
    i, j, k = 5, 17, 30
    x = torch.tensor([[i / 32, j / 32, k / 32]]) * 2 - 1
    row = ((i * 1) ^ (j * 2654435761) ^ (k * 805459861)) % 64
    assert enc(x)[0].tolist() == pytest.approx([row, -row])


def test_hash_gradients_reach_only_the_touched_rows():
    enc = HashEncoding(levels=1, features=2, log2_size=10, min_res=4, max_res=4)
    enc(torch.tensor([[0.1, -0.3, 0.6]])).sum().backward()
    touched = (enc.table.grad[0].abs().sum(-1) > 0).sum().item()
    assert touched == 8
    assert enc.table.grad[0].sum().item() == pytest.approx(2.0, rel=1e-5)  # trilinear weights sum to 1, F = 2


def test_planes_multiply_bilinear_lookups():
    enc = PlaneEncoding(dims=3, features=1, min_res=5, scales=1)
    coords = torch.linspace(-1, 1, 5)
    with torch.no_grad():  # planes linear in their coordinates: bilinear interpolation is then exact
        for g, (a, b) in enumerate(enc.groups[0]):
            col, row = coords[None, :], coords[:, None]
            enc.planes[0][g, 0] = 2 + 0.5 * col + 0.25 * row + 0.1 * a + 0.05 * b
    x = torch.tensor(np.random.default_rng(1).uniform(-1, 1, (30, 3)), dtype=torch.float32)
    want = torch.ones(30)
    for a, b in enc.pairs:
        want = want * (2 + 0.5 * x[:, a] + 0.25 * x[:, b] + 0.1 * a + 0.05 * b)
    assert torch.allclose(enc(x)[:, 0], want, rtol=1e-5)


def test_space_time_planes_start_static():
    enc = PlaneEncoding(dims=4, features=4, min_res=8, scales=2, time_res=6)
    assert len(enc.pairs) == 6 and enc.out_dim == 8
    x = torch.rand(10, 3) * 2 - 1
    at = [enc(torch.cat([x, torch.full((10, 1), t)], -1)) for t in (-1.0, 0.2, 1.0)]
    assert torch.allclose(at[0], at[1]) and torch.allclose(at[0], at[2])


def test_frame_planes_are_each_frames_own_and_blend_linearly_between_frames():
    """At frame k's time the feature is frame k's tri-plane lookup alone (its gradient reaches no other frame);
    a quarter of the way to frame k + 1 it is 3/4 of one and 1/4 of the other."""
    enc = FramePlaneEncoding(frames=5, features=3, min_res=4, scales=2)
    assert enc.out_dim == 6 and len(enc.space_planes()) == 5 * 2 and enc.time_planes() == []
    x = torch.rand(8, 3) * 2 - 1
    times = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0])  # frames 0..4
    for k, t in enumerate(times):
        assert torch.allclose(enc(torch.cat([x, t.expand(8, 1)], -1)), enc.frames[k](x))
    quarter = enc(torch.cat([x, torch.full((8, 1), 0.125)], -1))  # 1/4 of the way from frame 2 to frame 3
    assert torch.allclose(quarter, 0.75 * enc.frames[2](x) + 0.25 * enc.frames[3](x), atol=1e-6)
    mixed = torch.cat([torch.cat([x[:4], torch.full((4, 1), -0.5)], -1), torch.cat([x[4:], torch.ones(4, 1)], -1)])
    enc(mixed).sum().backward()  # points of two times in one batch: each reads its own frame's planes
    touched = [any(p.grad is not None and p.grad.abs().sum() > 0 for p in f.parameters()) for f in enc.frames]
    assert touched == [False, True, False, False, True]


def test_fields_run_on_grid_encodings():
    st = StaticField(FieldConfig(depth=2, width=16, skip=2, use_viewdirs=False, encoding="hash",
                                 hash=HashConfig(levels=4, log2_size=8, min_res=4, max_res=32)))
    out = st(torch.rand(5, 7, 3) * 2 - 1)
    assert out.rgb.shape == (5, 7, 3) and out.sigma.shape == (5, 7) and out.blend.shape == (5, 7)
    dy = DynamicField(FieldConfig(depth=2, width=16, skip=2, use_viewdirs=False, encoding="planes",
                                  planes=PlaneConfig(features=4, min_res=8, scales=2, time_res=5)))
    out = dy(torch.rand(5, 7, 3) * 2 - 1, torch.zeros(5, 7))
    assert out.flow_fwd.shape == (5, 7, 3) and out.disocc_bwd.shape == (5, 7)
    with pytest.raises(ValueError, match="static field only"):
        DynamicField(FieldConfig(encoding="hash"))
    dy = DynamicField(FieldConfig(depth=2, width=16, skip=2, use_viewdirs=False, encoding="frames",
                                  planes=PlaneConfig(features=4, min_res=8, scales=2, time_res=4)))
    assert dy(torch.rand(5, 7, 3) * 2 - 1, torch.rand(5, 7) * 2 - 1).rgb.shape == (5, 7, 3)
    with pytest.raises(ValueError, match="dynamic field only"):
        StaticField(FieldConfig(encoding="frames"))


def test_deformed_dynamic_field_reads_its_canonical_space_at_the_offset():
    from nsff_core.fields import DeformedDynamicField, dynamic_field

    cfg = FieldConfig(depth=2, width=16, skip=2, use_viewdirs=False, encoding="deform",
                      planes=PlaneConfig(features=4, min_res=8, scales=2))
    field = dynamic_field(cfg)
    assert isinstance(field, DeformedDynamicField)
    x, t = torch.rand(5, 7, 3) * 2 - 1, torch.full((5, 7), 0.3)
    out = field(x, t)
    # it starts as (nearly) the identity map, with flows that are not all zero (L_dy sees a moving field)
    assert (out.canonical - x).abs().max() < 0.05 and out.flow_fwd.abs().max() > 0.01
    with torch.no_grad():  # a pure translation: Delta = (0.2, -0.1, 0) everywhere
        field.motion_out.weight[:3] = 0
        field.motion_out.bias[:3] = torch.tensor([0.2, -0.1, 0.0])
    moved = field(x, t)
    assert torch.allclose(moved.canonical, x + torch.tensor([0.2, -0.1, 0.0]))
    h = field.sigma_rgb(field.trunk(field.encoder(x + torch.tensor([0.2, -0.1, 0.0]))))
    assert torch.allclose(moved.rgb, torch.sigmoid(h[..., 1:4]), atol=1e-6)
    assert torch.allclose(moved.sigma, torch.relu(h[..., 0]), atol=1e-6)


def test_trunk_activations():
    from nsff_core.fields import Trunk

    torch.manual_seed(0)
    x = torch.randn(6, 5)
    for name, act in (("relu", torch.relu), ("silu", torch.nn.functional.silu)):
        trunk = Trunk(5, depth=2, width=8, skip=2, activation=name)
        expect = act(trunk.layers[1](act(trunk.layers[0](x))))  # skip past the end: no re-concat
        assert torch.allclose(trunk(x), expect, atol=1e-6)
    with pytest.raises(ValueError, match="relu or silu"):
        Trunk(5, 2, 8, 2, activation="gelu")
