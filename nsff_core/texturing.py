"""Image-based rendering on the learned geometry: the pure functions a textured render is made of (torch,
batched over K source frames and R points).

A textured render keeps the fields' geometry and takes the colour from the footage: each output pixel's layer
(static, dynamic) has a surface point X; X is projected into source frames, each source's view of it is
weighed by how well it sees X (its own rendered depth agrees, inside its image, outside its motion mask for
static content) and by how close its viewing ray is to the output's (the unstructured lumigraph, Buehler et
al. 2001: angle and resolution penalties, the k best blended with weights that reach 0 at the (k+1)-th), and
the blend replaces the layer's field colour in the share of the weight that sees X. Every weight is continuous
in X, so the colour passes from texture to field colour without a seam.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from nsff_core.rays import pinhole

# a source that cannot see a point (depth disagrees, off its image, in its mask) is pushed past every visible
# one in the ULR ranking by this many radians of penalty (far past pi), so where fewer sources than the blend's
# k are at hand it weighs ~1% of even a distant visible one: it neither colours the point nor lowers its
# confidence
HIDDEN_PENALTY = 100.0
INSIDE_RAMP_PX = 2.0  # a source's view of a point fades out over this many pixels to its image's border


def project_into(X: torch.Tensor, c2w: torch.Tensor, intr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Points X [K, R, 3] (world) into K cameras c2w [K, 4, 4] with intrinsics rows intr [K, 4] = (fx, fy, cx,
    cy) -> pixels uv [K, R, 2] (centres at col + 0.5) and view-axis depths z [K, R] (<= 0 behind the camera)."""
    fx, fy, cx, cy = (intr[:, i:i + 1] for i in range(4))
    # R^T (x - t) for each camera as one batched product (rays.project would broadcast R to every point)
    return pinhole(torch.bmm(X - c2w[:, None, :3, 3], c2w[:, :3, :3]), fx, fy, cx, cy)


def sample_maps(maps: torch.Tensor, uv: torch.Tensor, width: int, height: int, mode: str = "bilinear"
                ) -> torch.Tensor:
    """Per-source maps [K, C, H', W'] read at pixels uv [K, R, 2] of a W x H image (any H' x W' of the same
    frame: the reading is in normalised coordinates) -> [K, R, C]; outside the image the border's value."""
    scale = uv.new_tensor([2.0 / width, 2.0 / height])
    grid = (uv * scale - 1.0)[:, :, None, :]  # align_corners=False: pixel centres at (col + 0.5) / W * 2 - 1
    out = F.grid_sample(maps, grid.to(maps.dtype), mode=mode, padding_mode="border", align_corners=False)
    return out[..., 0].permute(0, 2, 1)


def inside_weight(uv: torch.Tensor, width: int, height: int, ramp_px: float = INSIDE_RAMP_PX) -> torch.Tensor:
    """1 well inside a W x H image, falling linearly to 0 over `ramp_px` pixels to its border: uv [K, R, 2] ->
    [K, R]."""
    u, v = uv.unbind(-1)
    margin = torch.minimum(torch.minimum(u, width - u), torch.minimum(v, height - v))
    return (margin / ramp_px).clamp(0.0, 1.0)


def disparity_gap(z: torch.Tensor, seen: torch.Tensor, near: float = 1.0) -> torch.Tensor:
    """2 near (1 / z - 1 / seen): how far a point of depth z lies in front of (> 0) or behind (< 0) the surface a
    source saw at depth `seen` along the same ray, in NDC disparity. Any shape; depths > 0."""
    return 2.0 * near * (1.0 / z.clamp_min(1e-12) - 1.0 / seen.clamp_min(1e-12))


def depth_agreement(z: torch.Tensor, seen: torch.Tensor, tolerance: float, near: float = 1.0) -> torch.Tensor:
    """How surely a source sees a point: 1 where the point's depth z [K, R] in that camera equals the depth the
    source saw there, `seen` [K, R], falling linearly to 0 where their NDC disparities 2 near / z differ by
    `tolerance` (the fields' depth is as certain in NDC as their samples are dense, whatever the distance); 0
    behind the camera or where the source saw nothing. -> [K, R]."""
    ok = (z > 0) & (seen > 0)
    gap = disparity_gap(z, seen, near)
    return torch.where(ok, (1.0 - gap.abs() / tolerance).clamp(0.0, 1.0), torch.zeros_like(z))


def surface_crossings(gap: torch.Tensor, valid: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where rays first pass from in front of a source's depth surface to behind it: gap [K, R, M] the
    `disparity_gap` of each ray's M samples s [R, M] (increasing) against the source's depth there, valid [K, R, M]
    where the source has that depth. -> (s at the first crossing, linear between the two samples, [K, R]; whether
    there is one, [K, R] bool). A ray meets a source's surface there: what the source saw along the ray."""
    cross = (gap[..., :-1] > 0) & (gap[..., 1:] <= 0) & valid[..., :-1] & valid[..., 1:]
    m = torch.argmax(cross.to(gap.dtype), -1, keepdim=True)  # the first crossing (0 where there is none)
    g0, g1 = gap.gather(-1, m), gap.gather(-1, m + 1)
    a = (g0 / (g0 - g1).clamp_min(1e-12)).clamp(0.0, 1.0)
    sk = s.expand_as(gap)
    s_cross = sk.gather(-1, m) * (1 - a) + sk.gather(-1, m + 1) * a
    return s_cross[..., 0], cross.any(-1)


def thickness_weight(thickness: torch.Tensor, scale: float) -> torch.Tensor:
    """exp(-(thickness / scale)^2): how much a layer whose weight lies `thickness` [R] deep along its ray (NDC)
    is one surface to texture -> [R]."""
    return torch.exp(-(thickness / scale) ** 2)


def first_then(colour_a: torch.Tensor, conf_a: torch.Tensor, colour_b: torch.Tensor, conf_b: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Texture a where it is confident, texture b in what is left: (colour [R, 3], confidence [R]) with
    confidence c = c_a + (1 - c_a) c_b and colour (c_a a + (1 - c_a) c_b b) / c (0 where c = 0)."""
    wb = (1.0 - conf_a) * conf_b
    conf = conf_a + wb
    colour = (conf_a[:, None] * colour_a + wb[:, None] * colour_b) / conf.clamp_min(1e-12)[:, None]
    return colour, conf


def ray_angles(X: torch.Tensor, eye: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Angle (radians) at each point between the ray from the output camera eye [3] and the ray from each
    source's centre centres [K, 3]: X [K, R, 3] (each source's own point) or [1, R, 3] (one for all)
    -> [K, R]."""
    a, b = X - eye, X - centres[:, None]
    # atan2(|a x b|, a . b): exact near 0, where arccos of a rounded dot product is off by 1e-4 rad and more
    return torch.atan2(torch.linalg.cross(a, b).norm(dim=-1), (a * b).sum(-1))


def resolution_penalty(X: torch.Tensor, eye: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """ULR's resolution term: max(0, |X - C_k| / |X - eye| - 1), how much farther (so coarser) each source sees
    a point than the output camera. X [K, R, 3] or [1, R, 3] (as `ray_angles`), eye [3], centres [K, 3] -> [K, R]."""
    far = (X - centres[:, None]).norm(dim=-1)
    near = (X - eye).norm(dim=-1).clamp_min(1e-9)
    return (far / near - 1.0).clamp_min(0.0)


def ulr_weights(penalty: torch.Tensor, sees: torch.Tensor, k: int) -> torch.Tensor:
    """Unstructured lumigraph blending weights [K, R] from each source's penalty [K, R] (>= 0) and how surely it
    sees the point, sees [K, R] in [0, 1]: a hidden source's penalty is raised by `HIDDEN_PENALTY` (1 - sees),
    the (k + 1)-th smallest penalty p_t is the threshold, and w = max(0, 1 - p / p_t) / p (each weight 0 where
    the ranking changes, so the blend has no seam). With K <= k sources there is no (k + 1)-th: every source
    weighs 1 / p. Not normalised."""
    p = (penalty + HIDDEN_PENALTY * (1.0 - sees)).clamp_min(1e-6)
    if p.shape[0] <= k:
        return 1.0 / p
    threshold = torch.kthvalue(p, k + 1, dim=0).values
    return (1.0 - p / threshold).clamp_min(0.0) / p


def blend_sources(colours: torch.Tensor, weights: torch.Tensor, sees: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The sources' colours [K, R, 3] blended with weights [K, R] times how surely each sees the point, sees
    [K, R] -> (colour [R, 3], confidence [R]: the share of the weight that sees the point, in [0, 1]; 0 where no
    source weighs anything, and the colour there is 0)."""
    w = weights * sees
    total = weights.sum(0)
    seen = w.sum(0)
    colour = (w[..., None] * colours).sum(0) / seen.clamp_min(1e-12)[:, None]
    return colour, torch.where(total > 0, seen / total.clamp_min(1e-12), torch.zeros_like(total))


def recolour_layer(rgb: torch.Tensor, opacity: torch.Tensor, texture: torch.Tensor, confidence: torch.Tensor
                   ) -> torch.Tensor:
    """A layer's premultiplied field colour rgb [R, 3] of opacity [R] with `texture` [R, 3] in the share
    `confidence` [R]: rgb (1 - c) + opacity c texture (the same as replacing every sample's colour c_k by
    c texture + (1 - c) c_k, since compositing is linear in the colours) -> [R, 3]."""
    c = confidence[:, None]
    return rgb * (1.0 - c) + opacity[:, None] * c * texture


def sharpness(blur_px: torch.Tensor, scale: float) -> torch.Tensor:
    """A source pixel's weight for being sharp: 1 / (1 + (b / scale)^2) for the blur kernel's spread b (pixels)."""
    return 1.0 / (1.0 + (blur_px / scale) ** 2)
