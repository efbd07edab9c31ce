"""The two radiance fields of NSFF (design note section 1): static and dynamic with scene flow.

Both take points in NDC. Densities come out activated (ReLU or softplus, with optional training noise on
the raw value), colours through a sigmoid.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from nsff_core.config import FieldConfig, ProposalConfig
from nsff_core.encodings import (
    FramePlaneEncoding,
    FrequencyEncoding,
    HashEncoding,
    PlaneEncoding,
    encoded_size,
    positional_encoding,
)


class Trunk(nn.Module):
    """A ReLU (or SiLU) MLP `depth` x `width` whose input is concatenated again after layer `skip`."""

    def __init__(self, in_dim: int, depth: int, width: int, skip: int, activation: str = "relu"):
        super().__init__()
        if activation not in ("relu", "silu"):
            raise ValueError(f"an MLP's activation is relu or silu, not {activation!r}")
        self.skip, self.silu = skip, activation == "silu"
        layers = []
        for i in range(depth):
            d_in = in_dim if i == 0 else width + (in_dim if i == skip + 1 else 0)
            layers.append(nn.Linear(d_in, width))
        self.layers = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for i, layer in enumerate(self.layers):
            if i == self.skip + 1:
                h = torch.cat([h, x], -1)
            # ReLU in place: no second activation-sized buffer (SiLU's backward needs its input)
            h = nn.functional.silu(layer(h)) if self.silu else layer(h).relu_()
        return h


def activate_density(raw: torch.Tensor, activation: str, noise_std: float) -> torch.Tensor:
    """sigma = act(raw + noise); noise only while training (noise_std > 0), as in NeRF / NSFF."""
    if noise_std > 0:
        raw = raw + torch.randn_like(raw) * noise_std
    if activation == "relu":
        return torch.relu(raw)
    if activation == "softplus":
        return nn.functional.softplus(raw)
    raise ValueError(f"model.density_activation must be 'relu' or 'softplus', not {activation!r}")


def make_encoder(cfg: FieldConfig, channels: int) -> nn.Module:
    """The point encoding a field config names; the module's `out_dim` is its width."""
    g, p = cfg.hash, cfg.planes
    if cfg.encoding == "frequency":
        return FrequencyEncoding(channels, cfg.pos_freqs)
    if cfg.encoding == "hash" and channels == 3:
        return HashEncoding(g.levels, g.features, g.log2_size, g.min_res, g.max_res)
    if cfg.encoding == "planes":
        return PlaneEncoding(channels, p.features, p.min_res, p.scales, p.time_res)
    if cfg.encoding == "frames" and channels == 4:
        return FramePlaneEncoding(p.time_res, p.features, p.min_res, p.scales)
    raise ValueError(f"encoding {cfg.encoding!r} is not one of frequency, hash (static field only), planes, "
                     "frames (dynamic field only)")


class _Field(nn.Module):
    def __init__(self, cfg: FieldConfig, in_channels: int, extra_outputs: int):
        super().__init__()
        self.cfg = cfg
        self.encoder = make_encoder(cfg, in_channels)
        self.trunk = Trunk(self.encoder.out_dim, cfg.depth, cfg.width, cfg.skip)
        self.sigma_extra = nn.Linear(cfg.width, 1 + extra_outputs)
        if cfg.use_viewdirs:
            self.feature = nn.Linear(cfg.width, cfg.width)
            self.rgb = nn.Sequential(nn.Linear(cfg.width + encoded_size(3, cfg.dir_freqs), cfg.width // 2),
                                     nn.ReLU(), nn.Linear(cfg.width // 2, 3))
        else:
            self.rgb = nn.Linear(cfg.width, 3)

    def _run(self, x_in: torch.Tensor, d: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.trunk(self.encoder(x_in))
        out = self.sigma_extra(h)
        if self.cfg.use_viewdirs:
            d = d / d.norm(dim=-1, keepdim=True)
            rgb = self.rgb(torch.cat([self.feature(h), positional_encoding(d, self.cfg.dir_freqs)], -1))
        else:
            rgb = self.rgb(h)
        return out[..., 0], out[..., 1:], torch.sigmoid(rgb)


@dataclass
class StaticOutput:
    rgb: torch.Tensor  # [..., 3]
    sigma: torch.Tensor  # [...]
    blend: torch.Tensor  # [...] v in (0, 1): the dynamic share at this point


class StaticField(_Field):
    """(x, d) -> rgb, sigma, blend weight v (v does not depend on the view direction)."""

    def __init__(self, cfg: FieldConfig, activation: str = "relu"):
        super().__init__(cfg, 3, 1)
        self.activation = activation

    def forward(self, x: torch.Tensor, d: torch.Tensor | None = None, noise_std: float = 0.0) -> StaticOutput:
        """x: [..., 3] NDC points; d: [..., 3] ray directions (used when cfg.use_viewdirs)."""
        raw_sigma, extra, rgb = self._run(x, d)
        return StaticOutput(rgb, activate_density(raw_sigma, self.activation, noise_std), torch.sigmoid(extra[..., 0]))


@dataclass
class DynamicOutput:
    rgb: torch.Tensor  # [..., 3]
    sigma: torch.Tensor  # [...]
    flow_fwd: torch.Tensor  # [..., 3] scene flow to the next frame (NDC offset)
    flow_bwd: torch.Tensor  # [..., 3] scene flow to the previous frame
    disocc_fwd: torch.Tensor  # [...] p_{i->i+1} in (0, 1)
    disocc_bwd: torch.Tensor  # [...] p_{i->i-1}
    canonical: torch.Tensor | None = None  # [..., 3] where the point lies in the canonical space (deform fields)


class DynamicField(_Field):
    """(x, t, d) -> rgb, sigma, scene flow to t-1 and t+1 (tanh), disocclusion weights (sigmoid)."""

    def __init__(self, cfg: FieldConfig, activation: str = "relu"):
        super().__init__(cfg, 4, 8)
        self.activation = activation

    def forward(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor | None = None,
                noise_std: float = 0.0) -> DynamicOutput:
        """x: [..., 3] NDC points; t: [...] field time in [-1, 1]; d: [..., 3] ray directions."""
        raw_sigma, extra, rgb = self._run(torch.cat([x, t[..., None].to(x.dtype)], -1), d)
        flow = torch.tanh(extra[..., :6])
        disocc = torch.sigmoid(extra[..., 6:8])
        return DynamicOutput(rgb, activate_density(raw_sigma, self.activation, noise_std),
                             flow[..., 3:6], flow[..., 0:3], disocc[..., 1], disocc[..., 0])


class DeformedDynamicField(nn.Module):
    """The dynamic field as a deformation of one canonical space (D-NeRF / Nerfies style, `encoding="deform"`):
    (x, t, d) -> the same outputs as `DynamicField`, plus the canonical point.

    A small motion MLP on PE(x) and PE(t) gives the offset to the canonical space, Delta(x, t), NSFF's scene
    flows (tanh) and disocclusion weights (sigmoid); tri-planes at x_c = x + Delta(x, t) and a small head give
    density and colour. What moves keeps its texture in one place of the canonical space, seen by every frame,
    instead of a 4D field having to learn each frame's copy of it. The flows stay NSFF's own outputs (L_geo,
    L_pho, splatting use them); `losses.canonical_consistency_loss` ties them to Delta.
    """

    def __init__(self, cfg: FieldConfig, activation: str = "relu"):
        super().__init__()
        self.cfg, self.activation = cfg, activation
        m = cfg.deform
        self.motion_in = encoded_size(3, m.pos_freqs) + encoded_size(1, m.time_freqs)
        # skip past the end: no re-concat
        self.motion = Trunk(self.motion_in, m.depth, m.width, skip=m.depth, activation=m.activation)
        self.motion_out = nn.Linear(m.width, 3 + 6 + 2)
        with torch.no_grad():  # Delta starts near 0: the canonical space is the scene at first. The flows keep
            self.motion_out.weight[:3].mul_(0.01)  # their random start: zero flows would make L_dy call every
            self.motion_out.bias[:3].zero_()  # point static and remove the dynamic field before it learns

        p = cfg.planes
        self.encoder = PlaneEncoding(3, p.features, p.min_res, p.scales)
        self.trunk = Trunk(self.encoder.out_dim, cfg.depth, cfg.width, cfg.skip)
        self.sigma_rgb = nn.Linear(cfg.width, 4)

    def motion_parameters(self) -> list[nn.Parameter]:
        """The motion MLP's parameters (their own learning rate, `deform.lr_scale`)."""
        return [*self.motion.parameters(), *self.motion_out.parameters()]

    def _motion(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The motion MLP's raw outputs [..., 11]: offset (3), flows (6), disocclusion (2)."""
        m = self.cfg.deform
        code = torch.cat([positional_encoding(x, m.pos_freqs),
                          positional_encoding(t[..., None].to(x.dtype), m.time_freqs)], -1)
        return self.motion_out(self.motion(code))

    def canonical_of(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x: [..., 3] NDC points; t: [...] field time -> their canonical points [..., 3] (the motion MLP only)."""
        return x + self._motion(x, t)[..., 0:3]

    def forward(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor | None = None,
                noise_std: float = 0.0) -> DynamicOutput:
        """x: [..., 3] NDC points; t: [...] field time in [-1, 1]; d: unused (colour is view independent)."""
        out = self._motion(x, t)
        canonical = x + out[..., 0:3]
        flow = torch.tanh(out[..., 3:9])
        disocc = torch.sigmoid(out[..., 9:11])
        h = self.sigma_rgb(self.trunk(self.encoder(canonical)))
        return DynamicOutput(torch.sigmoid(h[..., 1:4]), activate_density(h[..., 0], self.activation, noise_std),
                             flow[..., 3:6], flow[..., 0:3], disocc[..., 1], disocc[..., 0], canonical)


def dynamic_field(cfg: FieldConfig, activation: str = "relu") -> nn.Module:
    """The dynamic field a config names: a deformed canonical space (`encoding="deform"`) or a 4D field."""
    return DeformedDynamicField(cfg, activation) if cfg.encoding == "deform" else DynamicField(cfg, activation)


class ProposalField(nn.Module):
    """(x, t) -> sigma only: the proposal sampler's field (mip-NeRF 360), K-planes and one small hidden layer.

    It never renders colour; `losses.proposal_loss` trains its weights to bound the model's along every ray.
    """

    def __init__(self, cfg: ProposalConfig):
        super().__init__()
        p = cfg.planes
        self.encoder = PlaneEncoding(4, p.features, p.min_res, p.scales, p.time_res)
        self.head = nn.Sequential(nn.Linear(self.encoder.out_dim, cfg.width), nn.ReLU(inplace=True),
                                  nn.Linear(cfg.width, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x: [..., 3] NDC points; t: [...] field time in [-1, 1] -> sigma [...] (softplus)."""
        raw = self.head(self.encoder(torch.cat([x, t[..., None].to(x.dtype)], -1)))[..., 0]
        return nn.functional.softplus(raw)
