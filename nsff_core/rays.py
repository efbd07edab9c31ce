"""Camera rays, NDC space and projection (torch; pure, shape-documented functions).

World here is the *normalised* scene frame (the average pose at the origin, scale 1/(0.9 near), see
`prepare.bounds`), cameras are OpenGL camera-to-world matrices. NSFF works in the NDC space of the
forward-facing LLFF setup: x_ndc = -a_x X/Z, y_ndc = -a_y Y/Z, z_ndc = 1 + 2 n / Z with a_x = 2 f_x / W,
a_y = 2 f_y / H and the near plane n = 1. It is one fixed projective warp of world space shared by all
cameras (straight rays stay straight), so scene flow is simply an NDC offset.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class NDC:
    """The NDC warp's constants: a_x = 2 f_x / W, a_y = 2 f_y / H of the scene's cameras, near plane."""

    ax: float
    ay: float
    near: float = 1.0

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class NDCRays:
    """R rays in NDC, with the world view direction the fields' colour branch sees."""

    origins: torch.Tensor  # [R, 3] on the near plane (z_ndc = -1)
    directions: torch.Tensor  # [R, 3] o + s d, s in [0, 1], spans the near plane to infinity
    viewdirs: torch.Tensor  # [R, 3] unit world directions


def camera_rays(c2w: torch.Tensor, fx: float, fy: float, cx: float, cy: float, uv: torch.Tensor,
                origin_offset: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through pixel positions.

    c2w: [4, 4] or [..., 4, 4] broadcastable with uv's leading dims; uv: [..., 2] continuous pixel coords
    (centres at col + 0.5); origin_offset: [..., 2] optional shift of the origin in the camera's x-y plane
    (the blur kernel's dO). Returns origins [..., 3] and directions [..., 3] (camera-z component -1, not unit).
    """
    x = (uv[..., 0] - cx) / fx
    y = -(uv[..., 1] - cy) / fy
    d_cam = torch.stack([x, y, -torch.ones_like(x)], -1)
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    d = (R @ d_cam.unsqueeze(-1)).squeeze(-1)
    if origin_offset is None:
        o = t.expand_as(d)
    else:
        o_cam = torch.cat([origin_offset, torch.zeros_like(origin_offset[..., :1])], -1)
        o = (R @ o_cam.unsqueeze(-1)).squeeze(-1) + t
    return o, d


def to_ndc(o: torch.Tensor, d: torch.Tensor, ndc: NDC) -> tuple[torch.Tensor, torch.Tensor]:
    """World rays o, d: [..., 3] -> NDC rays o_ndc, d_ndc: [..., 3]; the origin moves to the near plane
    (z_ndc = -1) and o_ndc + s d_ndc for s in [0, 1] spans the near plane (s = 0) to infinity (s = 1)."""
    n = ndc.near
    s = -(n + o[..., 2]) / d[..., 2]
    o = o + s[..., None] * d
    ox, oy, oz = o.unbind(-1)
    dx, dy, dz = d.unbind(-1)
    o_ndc = torch.stack([-ndc.ax * ox / oz, -ndc.ay * oy / oz, 1 + 2 * n / oz], -1)
    d_ndc = torch.stack([-ndc.ax * (dx / dz - ox / oz), -ndc.ay * (dy / dz - oy / oz), -2 * n / oz], -1)
    return o_ndc, d_ndc


def world_to_ndc(x: torch.Tensor, ndc: NDC) -> torch.Tensor:
    """Points [..., 3] world -> NDC."""
    X, Y, Z = x.unbind(-1)
    return torch.stack([-ndc.ax * X / Z, -ndc.ay * Y / Z, 1 + 2 * ndc.near / Z], -1)


def ndc_to_world(x: torch.Tensor, ndc: NDC) -> torch.Tensor:
    """Points [..., 3] NDC -> world (inverse of `world_to_ndc`; z_ndc < 1 is in front of the near plane)."""
    w = x[..., 2] - 1
    # z_ndc = 1 is infinitely far: keep the sign, avoid 0 / 0 (one NaN ray would poison the whole step)
    w = torch.where(w.abs() < 1e-6, torch.full_like(w, -1e-6), w)
    Z = 2 * ndc.near / w
    return torch.stack([-x[..., 0] * Z / ndc.ax, -x[..., 1] * Z / ndc.ay, Z], -1)


def project(x: torch.Tensor, c2w: torch.Tensor, fx: float, fy: float, cx: float, cy: float
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """World points x: [..., 3] into an OpenGL camera c2w: [4, 4] (or broadcastable [..., 4, 4]).

    Returns pixel coords uv [..., 2] (centres at col + 0.5) and the depth in front of the camera [...].
    """
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    return pinhole((((x - t).unsqueeze(-2) @ R).squeeze(-2)), fx, fy, cx, cy)  # R^T (x - t)


def pinhole(cam: torch.Tensor, fx, fy, cx, cy) -> tuple[torch.Tensor, torch.Tensor]:
    """Points in an OpenGL camera's frame cam: [..., 3] (looking along -z) -> pixel coords uv [..., 2] (centres
    at col + 0.5) and the depth in front of the camera [...]."""
    z = -cam[..., 2]
    u = fx * cam[..., 0] / z + cx
    v = -fy * cam[..., 1] / z + cy
    return torch.stack([u, v], -1), z


def pixel_centres(width: int, height: int, device=None) -> torch.Tensor:
    """Every pixel centre (u, v) = (col + 0.5, row + 0.5) of a width x height image, row by row: [H * W, 2]."""
    v, u = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij")
    return torch.stack([u, v], -1).reshape(-1, 2).float() + 0.5


def stratified_depths(n_rays: int, n_samples: int, perturb: bool, generator: torch.Generator | None = None,
                      device=None) -> torch.Tensor:
    """Sample positions s: [R, S] in NDC depth [0, 1], evenly spaced, jittered within bins when `perturb`."""
    edges = torch.linspace(0.0, 1.0, n_samples + 1, device=device)
    lo, hi = edges[:-1], edges[1:]
    if perturb:
        u = torch.rand(n_rays, n_samples, generator=generator, device=device)
        return lo + (hi - lo) * u
    return ((lo + hi) / 2).expand(n_rays, n_samples).clone()
