"""Input encodings for the fields: NeRF's frequency encoding, and the grid encodings of the fast presets."""
from __future__ import annotations

import itertools
import math

import torch
from torch import nn


def positional_encoding(x: torch.Tensor, n_freqs: int, include_input: bool = True) -> torch.Tensor:
    """NeRF's frequency encoding: x [..., C] -> [..., C (include_input + 2 n_freqs)].

    Channels: x, then sin(2^k x) and cos(2^k x) for k = 0 .. n_freqs-1 (frequencies 2^k, not 2^k pi, as in
    the official NeRF / NSFF code).
    """
    parts = [x] if include_input else []
    for k in range(n_freqs):
        parts += [torch.sin(x * 2.0 ** k), torch.cos(x * 2.0 ** k)]
    return torch.cat(parts, -1)


def encoded_size(channels: int, n_freqs: int, include_input: bool = True) -> int:
    """Width of `positional_encoding` for `channels` inputs."""
    return channels * (int(include_input) + 2 * n_freqs)


# ------------------------------------------------------------------------------------------- grid encodings
# Both take points in [-1, 1] (NDC space, field time) and clamp them there; both are pure PyTorch.

_PRIMES = (1, 2654435761, 805459861)  # Instant-NGP's spatial hash primes (the first dimension unscaled)


def hash_level_resolutions(levels: int, min_res: int, max_res: int) -> list[int]:
    """Instant-NGP's geometric series N_l = floor(N_min * b^l), b = exp((ln N_max - ln N_min) / (L - 1))."""
    if levels == 1:
        return [min_res]
    b = math.exp((math.log(max_res) - math.log(min_res)) / (levels - 1))
    return [math.floor(min_res * b ** lvl + 1e-6) for lvl in range(levels)]  # + 1e-6: 4 * 2.0 is 8, not 7


class HashEncoding(nn.Module):
    """Multi-resolution hash encoding (Mueller et al. 2022) of 3D points: x [..., 3] -> [..., L F].

    Level l is a grid of resolution N_l whose vertices index a table of 2^log2_size F-vectors: directly
    while (N_l + 1)^3 fits in the table, else by the spatial hash xor_i(c_i * pi_i) mod T. A point's
    feature is the trilinear interpolation of its cell's 8 vertex vectors.
    """

    def __init__(self, levels: int = 16, features: int = 2, log2_size: int = 16, min_res: int = 16,
                 max_res: int = 512):
        super().__init__()
        self.levels, self.features, self.size = levels, features, 2 ** log2_size
        res = hash_level_resolutions(levels, min_res, max_res)
        self.register_buffer("res", torch.tensor(res, dtype=torch.float32), persistent=False)
        self.register_buffer("dense", torch.tensor([(r + 1) ** 3 <= self.size for r in res]), persistent=False)
        self.table = nn.Parameter(torch.empty(levels, self.size, features).uniform_(-1e-4, 1e-4))
        self.register_buffer("primes", torch.tensor(_PRIMES), persistent=False)
        self.register_buffer("offsets", torch.arange(levels)[:, None] * self.size, persistent=False)  # [L, 1] rows
        self.out_dim = levels * features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        u = ((x.reshape(-1, 3).float() + 1) / 2).clamp(0, 1)  # [P, 3] in [0, 1]
        pos = u[:, None, :] * self.res[None, :, None]  # [P, L, 3]
        base = pos.floor().clamp(max=self.res[None, :, None] - 1)  # the last vertex belongs to the last cell
        frac = pos - base
        b = base.long()
        # the 8 corners by broadcasting per axis (cheaper than materialising [P, L, 8, 3] coordinates)
        c = torch.stack([b, b + 1], -1)  # [P, L, 3, 2]: axis, lower/upper vertex
        w = torch.stack([1 - frac, frac], -1)  # [P, L, 3, 2]
        r1 = (self.res.long() + 1)[None, :, None]
        dense = (c[:, :, 0, :, None, None] + r1[..., None, None] * (c[:, :, 1, None, :, None]
                 + r1[..., None, None] * c[:, :, 2, None, None, :]))  # [P, L, 2, 2, 2]
        hc = c * self.primes[None, None, :, None]
        hashed = (hc[:, :, 0, :, None, None] ^ hc[:, :, 1, None, :, None] ^ hc[:, :, 2, None, None, :]) & (self.size - 1)
        rows = torch.where(self.dense[None, :, None, None, None], dense, hashed).reshape(len(u), self.levels, 8)
        weight = (w[:, :, 0, :, None, None] * w[:, :, 1, None, :, None] * w[:, :, 2, None, None, :])
        feats = self.table.view(-1, self.features)[(rows + self.offsets).reshape(-1)].view(len(u), self.levels, 8, -1)
        out = (weight.reshape(len(u), self.levels, 8, 1) * feats).sum(-2)  # [P, L, F]
        return out.reshape(*lead, self.out_dim)


class PlaneEncoding(nn.Module):
    """Factorised planes (K-planes, Fridovich-Keil et al. 2023): points [..., D] -> [..., S F], D = 3
    (tri-planes xy, xz, yz) or 4 (+ the space-time planes xt, yt, zt; the 4th coordinate is time).

    At each of S scales (resolution min_res * 2^k) there is one F-channel plane per coordinate pair; a
    point's feature at a scale is the Hadamard product of its bilinear lookups in those planes, and the
    scales are concatenated. Time planes have `time_res` rows and start at 1, so the field starts static
    and learns motion where it needs it.
    """

    def __init__(self, dims: int = 4, features: int = 16, min_res: int = 32, scales: int = 3, time_res: int = 24):
        super().__init__()
        if dims not in (3, 4):
            raise ValueError(f"PlaneEncoding takes 3D or 4D points, not {dims}D")
        self.pairs = list(itertools.combinations(range(dims), 2))
        self.dims, self.scales, self.out_dim = dims, scales, features * scales
        # per scale, the space planes in one tensor and the time planes in another: one grid_sample each
        space = [(a, b) for a, b in self.pairs if b != 3]
        timed = [(a, b) for a, b in self.pairs if b == 3]
        self.groups = [g for g in (space, timed) if g]
        planes = []
        for k in range(scales):
            r = min_res * 2 ** k
            planes.append(nn.Parameter(torch.empty(len(space), features, r, r).uniform_(0.1, 0.5)))
            if timed:
                planes.append(nn.Parameter(torch.ones(len(timed), features, time_res, r)))
        self.planes = nn.ParameterList(planes)

    def space_planes(self) -> list[torch.Tensor]:
        """The xy, xz, yz planes of every scale: [3, F, r, r] each."""
        return list(self.planes[::len(self.groups)])

    def time_planes(self) -> list[torch.Tensor]:
        """The xt, yt, zt planes of every scale (4D only): [3, F, time_res, r] each, rows are time."""
        return list(self.planes[1::2]) if len(self.groups) == 2 else []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        p = x.reshape(-1, self.dims).float().clamp(-1, 1)
        # each group's lookup coordinates [G, P, 1, 2], shared by every scale
        grids = [torch.stack([p[:, [a, b]] for a, b in pairs])[:, :, None] for pairs in self.groups]
        out = []
        for k in range(self.scales):
            f = 1.0
            for g, grid in enumerate(grids):
                plane = self.planes[len(self.groups) * k + g]  # [G, F, rows, columns]
                v = nn.functional.grid_sample(plane, grid, mode="bilinear", align_corners=True)  # [G, F, P, 1]
                f = f * v[..., 0].prod(0).t()  # [P, F]
            out.append(f)
        return torch.cat(out, -1).reshape(*lead, self.out_dim)


class FramePlaneEncoding(nn.Module):
    """Tri-planes of their own for each of `frames` times: points (x, y, z, t) [..., 4] -> [..., S F].

    Frame k sits at field time -1 + 2k / (frames - 1); a point's feature is the linear blend, in time, of its
    tri-plane features (`PlaneEncoding(3)`) in the two nearest frames' planes. Nothing is shared across time,
    so what a moving subject looks like at each instant is a lookup of its own: a frequency MLP of (x, t) and
    K-planes' products both learnt the movers' texture only as a blur in the training budget (docs/subject.md).
    """

    def __init__(self, frames: int, features: int = 16, min_res: int = 32, scales: int = 3):
        super().__init__()
        if frames < 2:
            raise ValueError(f"FramePlaneEncoding needs at least 2 frames, not {frames}")
        self.frames = nn.ModuleList(PlaneEncoding(3, features, min_res, scales) for _ in range(frames))
        self.out_dim = features * scales

    def space_planes(self) -> list[torch.Tensor]:
        return [p for f in self.frames for p in f.space_planes()]

    def time_planes(self) -> list[torch.Tensor]:
        return []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        p = x.reshape(-1, 4).float()
        last = len(self.frames) - 1
        u = (p[:, 3].clamp(-1, 1) + 1) / 2 * last
        k0 = u.floor().clamp(max=last - 1).long()
        w = (u - k0)[:, None]  # [P, 1] the later frame's share
        out = p.new_zeros(len(p), self.out_dim)
        for k in k0.unique().tolist():
            m = k0 == k
            pts, wm = p[m, :3], w[m]
            f = self.frames[k](pts)
            if bool((wm > 0).any()):  # a training frame's own time needs one lookup, not two
                f = (1 - wm) * f + wm * self.frames[k + 1](pts)
            out[m] = f
        return out.reshape(*lead, self.out_dim)


class FrequencyEncoding(nn.Module):
    """`positional_encoding` as a module with its output width."""

    def __init__(self, channels: int, n_freqs: int):
        super().__init__()
        self.n_freqs, self.out_dim = n_freqs, encoded_size(channels, n_freqs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return positional_encoding(x, self.n_freqs)
