"""A procedural bullet-time set, ray-cast analytically in numpy.

A textured room (back wall and floor) with static spheres at several depths for parallax, and
moving spheres whose texture travels with them, so every quantity a reconstruction estimates has
an exact answer: colour, depth along the view axis, 2D optical flow between any two (camera, time)
pairs and the dynamic mask. Shading is Lambertian (view independent), as a radiance field assumes.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from nsff_core.cameras import Intrinsics, pixel_grid, pixel_rays, project

_FAR = 1e9


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice hash -> float in [0, 1); arrays of int64, same shape."""
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = h.astype(np.uint64) & np.uint64(0xFFFFFFFF)
    h = (h ^ (h >> np.uint64(15))) * np.uint64(0x2C1B3C6D) & np.uint64(0xFFFFFFFF)
    h = (h ^ (h >> np.uint64(12))) * np.uint64(0x297A2D39) & np.uint64(0xFFFFFFFF)
    h = h ^ (h >> np.uint64(15))
    return (h & np.uint64(0xFFFFFF)).astype(np.float32) / float(0x1000000)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3D value noise: p [N, 3] -> [N] in [0, 1]."""
    i0 = np.floor(p).astype(np.int64)
    f = (p - i0).astype(np.float32)
    w = f * f * (3 - 2 * f)  # smoothstep
    out = np.zeros(len(p), dtype=np.float32)
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1 - w[:, 0]
        for dy in (0, 1):
            wy = w[:, 1] if dy else 1 - w[:, 1]
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1 - w[:, 2]
                out += wx * wy * wz * _hash(i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz, seed)
    return out


def fbm(p: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value noise: p [N, 3] -> [N] roughly in [0, 1]."""
    total, amp, norm = np.zeros(len(p), dtype=np.float32), 1.0, 0.0
    for o in range(octaves):
        total += amp * value_noise(p * (2.0**o), seed + 101 * o)
        norm += amp
        amp *= 0.5
    return total / norm


@dataclass(frozen=True)
class Plane:
    normal: tuple[float, float, float]
    offset: float  # points x with normal . x = offset
    color: tuple[float, float, float]
    texture_scale: float


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    color: tuple[float, float, float]
    texture_scale: float
    # Dynamic spheres move: center(t) = center + amplitude * sin(2 pi (freq t + phase)) per axis.
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    freq: tuple[float, float, float] = (0.0, 0.0, 0.0)
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # a jump (start, end, height): between the normalised times start and end the centre rises on a parabola,
    # `height` at the middle
    jump: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def dynamic(self) -> bool:
        return any(a != 0 for a in self.amplitude) or self.jump[2] != 0

    def center_at(self, t: float) -> np.ndarray:
        """Centre [3] at normalised time t in [0, 1]."""
        c, a = np.array(self.center), np.array(self.amplitude)
        start, end, height = self.jump
        up = 4 * height * (t - start) * (end - t) / (end - start) ** 2 if start < t < end else 0.0
        return c + a * np.sin(2 * np.pi * (np.array(self.freq) * t + np.array(self.phase))) + np.array([0, up, 0])


@dataclass(frozen=True)
class SceneSet:
    planes: tuple[Plane, ...]
    spheres: tuple[Sphere, ...]
    light: tuple[float, float, float] = (0.4, 0.8, 0.45)
    seed: int = 7
    target: tuple[float, float, float] = (0.0, 0.0, -5.0)  # the point the capture's cameras circle and look at

    def is_dynamic(self, obj_id: np.ndarray) -> np.ndarray:
        """Object ids [...] -> bool [...]; id -1 is background (nothing hit)."""
        flags = np.array([False] * len(self.planes) + [s.dynamic for s in self.spheres] + [False])
        return flags[obj_id]


def default_set(texture_detail: float = 1.0) -> SceneSet:
    """The standard set: cameras orbit the point (0, 0, -5) at radius ~5 (see synthetic.capture).

    texture_detail scales every texture's frequency (below 1: smoother, easier scenes for quick tests)."""
    planes = (
        Plane((0.0, 0.0, 1.0), -11.0, (0.85, 0.75, 0.55), 1.3),  # back wall, z = -11
        Plane((0.0, 1.0, 0.0), -1.6, (0.45, 0.6, 0.8), 1.6),  # floor, y = -1.6
    )
    spheres = (
        Sphere((-1.7, -0.6, -4.2), 0.8, (0.9, 0.35, 0.3), 3.0),
        Sphere((1.9, -0.2, -6.6), 1.1, (0.35, 0.8, 0.4), 2.5),
        Sphere((0.2, 1.3, -8.2), 1.0, (0.7, 0.5, 0.9), 2.5),
        # The moving subject: swings left-right in front of the set while bobbing.
        Sphere((0.0, -0.5, -3.4), 0.5, (1.0, 0.85, 0.2), 4.0, (1.3, 0.35, 0.0), (0.5, 1.0, 0.0), (0.0, 0.25, 0.0)),
        # A second mover, further back, travelling on a small loop.
        Sphere((-0.6, 0.6, -6.0), 0.45, (0.2, 0.75, 0.95), 4.0, (0.6, 0.4, 0.5), (1.0, 1.0, 1.0), (0.0, 0.25, 0.0)),
    )
    if texture_detail != 1.0:
        planes = tuple(replace(p, texture_scale=p.texture_scale * texture_detail) for p in planes)
        spheres = tuple(replace(s, texture_scale=s.texture_scale * texture_detail) for s in spheres)
    return SceneSet(planes, spheres)


def studio_set(texture_detail: float = 1.0) -> SceneSet:
    """A set as a studio films it: the cameras circle (0, -0.7, -5), where a subject stands on the floor, sways
    and jumps (off the floor for a fifth of the clip); walls behind and on either side, static spheres behind."""
    planes = (
        Plane((0.0, 0.0, 1.0), -11.0, (0.85, 0.75, 0.55), 1.3),  # back wall, z = -11
        Plane((0.0, 1.0, 0.0), -1.6, (0.45, 0.6, 0.8), 1.6),  # floor, y = -1.6
        Plane((1.0, 0.0, 0.0), -7.0, (0.75, 0.8, 0.6), 1.4),  # left wall, x = -7
        Plane((-1.0, 0.0, 0.0), -7.0, (0.8, 0.6, 0.65), 1.4),  # right wall, x = 7
    )
    spheres = (
        Sphere((-2.0, -1.0, -7.5), 0.6, (0.9, 0.35, 0.3), 3.0),
        Sphere((2.2, -0.9, -7.0), 0.7, (0.35, 0.8, 0.4), 2.5),
        Sphere((0.0, 0.8, -8.5), 0.8, (0.7, 0.5, 0.9), 2.5),
        # the subject, standing on the floor (its centre 0.55 above it): sways right and back, jumps once
        Sphere((0.0, -1.05, -5.0), 0.55, (1.0, 0.85, 0.2), 4.0, (0.5, 0.0, 0.0), (0.5, 0.0, 0.0), (0.0, 0.0, 0.0),
               (0.45, 0.65, 0.6)),
    )
    if texture_detail != 1.0:
        planes = tuple(replace(p, texture_scale=p.texture_scale * texture_detail) for p in planes)
        spheres = tuple(replace(s, texture_scale=s.texture_scale * texture_detail) for s in spheres)
    return SceneSet(planes, spheres, target=(0.0, -0.7, -5.0))


def scene_set(name: str, texture_detail: float = 1.0) -> SceneSet:
    """The set called `name` (synthetic.config.SETS)."""
    return {"room": default_set, "studio": studio_set}[name](texture_detail)


@dataclass
class Hits:
    """Ray-cast result per ray: obj [R] (-1 = miss), t [R] ray distance, point [R, 3] world, normal [R, 3]."""

    obj: np.ndarray
    t: np.ndarray
    point: np.ndarray
    normal: np.ndarray


def intersect(scene: SceneSet, o: np.ndarray, d: np.ndarray, time: float) -> Hits:
    """Nearest hit of rays o, d [R, 3] (d unit) with the set at normalised `time`."""
    R = len(d)
    best_t = np.full(R, _FAR)
    obj = np.full(R, -1, dtype=np.int64)
    for k, pl in enumerate(scene.planes):
        n = np.array(pl.normal)
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (pl.offset - o @ n) / denom
        hit = (np.abs(denom) > 1e-9) & (t > 1e-4) & (t < best_t)
        best_t[hit], obj[hit] = t[hit], k
    for k, sp in enumerate(scene.spheres):
        c = sp.center_at(time)
        oc = o - c
        b = np.einsum("ij,ij->i", oc, d)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - sp.radius**2)
        sq = np.sqrt(np.maximum(disc, 0))
        t = np.where(-b - sq > 1e-4, -b - sq, -b + sq)
        hit = (disc > 0) & (t > 1e-4) & (t < best_t)
        best_t[hit], obj[hit] = t[hit], len(scene.planes) + k
    point = o + best_t[:, None] * d
    normal = np.zeros_like(point)
    for k, pl in enumerate(scene.planes):
        normal[obj == k] = pl.normal
    for k, sp in enumerate(scene.spheres):
        m = obj == len(scene.planes) + k
        normal[m] = (point[m] - sp.center_at(time)) / sp.radius
    return Hits(obj, best_t, point, normal)


def local_coords(scene: SceneSet, hits: Hits, time: float) -> np.ndarray:
    """Texture coordinates [R, 3]: world position for planes, object-relative for spheres (texture moves with it)."""
    p = hits.point.copy()
    for k, sp in enumerate(scene.spheres):
        m = hits.obj == len(scene.planes) + k
        p[m] = (p[m] - sp.center_at(time)) / sp.radius
    return p


def shade(scene: SceneSet, hits: Hits, time: float) -> np.ndarray:
    """Linear-light colour [R, 3] of each hit (black for misses)."""
    rgb = np.zeros((len(hits.obj), 3), dtype=np.float32)
    p = local_coords(scene, hits, time)
    light = np.array(scene.light) / np.linalg.norm(scene.light)
    objects = list(scene.planes) + list(scene.spheres)
    for k, ob in enumerate(objects):
        m = hits.obj == k
        if not m.any():
            continue
        q = p[m] * ob.texture_scale
        seed = scene.seed * 1000 + 17 * k
        # Large-scale tint per channel, sharp-edged dark blobs and fine speckle: rich in corners for SIFT.
        tint = np.stack([fbm(q, seed + c, 3) for c in range(3)], axis=-1)
        col = np.array(ob.color, dtype=np.float32) * (0.45 + 0.9 * tint)
        blobs = value_noise(q * 3.0 + 11.0, seed + 5)
        col = np.where((blobs > 0.62)[:, None], col * 0.25, col)
        col = np.where((blobs < 0.18)[:, None], 0.35 + 0.65 * col, col)
        col = col * (0.85 + 0.3 * value_noise(q * 14.0, seed + 9))[:, None]
        lam = 0.35 + 0.65 * np.clip(hits.normal[m] @ light, 0, None)
        rgb[m] = np.clip(col * lam[:, None], 0, 1)
    return rgb


def render(scene: SceneSet, c2w: np.ndarray, intr: Intrinsics, time: float, supersample: int = 2) -> np.ndarray:
    """sRGB image [H, W, 3] float in [0, 1], anti-aliased by `supersample`^2 rays per pixel."""
    s = supersample
    hi = intr.scaled(intr.width * s, intr.height * s)
    o, d = pixel_rays(c2w, hi)
    hits = intersect(scene, o.reshape(-1, 3), d.reshape(-1, 3), time)
    lin = shade(scene, hits, time).reshape(hi.height, hi.width, 3)
    lin = lin.reshape(intr.height, s, intr.width, s, 3).mean(axis=(1, 3))
    return linear_to_srgb(lin)


def geometry(scene: SceneSet, c2w: np.ndarray, intr: Intrinsics, time: float) -> tuple[Hits, np.ndarray]:
    """Hits at pixel centres (flattened [H*W]) and view-axis depth [H, W]."""
    o, d = pixel_rays(c2w, intr)
    hits = intersect(scene, o.reshape(-1, 3), d.reshape(-1, 3), time)
    _, z = project(hits.point, c2w, intr.matrix())
    return hits, z.reshape(intr.height, intr.width).astype(np.float32)


def flow_between(
    scene: SceneSet, hits: Hits, time: float, c2w_to: np.ndarray, time_to: float, intr: Intrinsics
) -> np.ndarray:
    """Ground-truth optical flow [H, W, 2] of the pixels whose hits are given, to camera `c2w_to` at `time_to`.

    Each surface point moves with its object (static points stay), then is projected into the target
    camera; the flow is target pixel minus source pixel centre (occlusion is not considered).
    """
    moved = hits.point.copy()
    for k, sp in enumerate(scene.spheres):
        m = hits.obj == len(scene.planes) + k
        moved[m] += sp.center_at(time_to) - sp.center_at(time)
    uv, _ = project(moved, c2w_to, intr.matrix())
    grid = pixel_grid(intr.width, intr.height).reshape(-1, 2)
    return (uv - grid).reshape(intr.height, intr.width, 2).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
