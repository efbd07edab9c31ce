"""Renders of a run's baked geometry by rasterisation (issue 49): no field is queried.

A trained run's geometry is already baked beside its source frames: each frame's depth map (sources/maps, the
fields' own render of the frame) and the subject layer (sources/subject). A view at time t is drawn from them:

    static    the depth maps of the `meshes` source frames nearest the view in viewing direction, each as a
              triangle mesh of its static pixels (outside its grown motion mask; split at depth steps over
              `edge_step`), rasterised with one z-buffer; each pixel's surface point is coloured as the ray-marched
              textured render colours its static layer (`sources.ViewTexture.colour_static`: unstructured-lumigraph
              weights over the nearest sources that see the point), the mesh's own frame's colour where none does
    movers    the frame nearest t: its moving pixels (its motion mask) as a mesh at its depth, in its own colours,
              in the same z-buffer
    subject   the subject layer at t over it, where the run has one, hidden where the drawn surface is nearer
    holes     pixels no mesh covers take the colour around them (`pull_push`)

The ray-marched textured render (`novel_views.render_at` with sources) stays the reference: the static surface
points here are the ones its fields render there, to the depth maps' accuracy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from nsff_core.cache import LRUCache
from nsff_core.cameras import Intrinsics
from nsff_core.frame_meshes import CANDIDATES, EDGE_STEP, MESHES, moving_pixels, static_pixels
from nsff_core.raster import grid_triangles, rasterize
from nsff_core.rays import camera_rays, pixel_centres
from nsff_core.sources import SourceFrames, ViewTexture
from nsff_core.subject.layer import SUBJECT, composite
from nsff_core import texturing as tx



def lift(depth: torch.Tensor, c2w: torch.Tensor, intr: Intrinsics) -> torch.Tensor:
    """A camera's pixel centres at view-axis depths depth [H, W] -> world points [H * W, 3] (c2w [4, 4], OpenGL)."""
    uv = pixel_centres(intr.width, intr.height, depth.device).to(depth.dtype)
    o, d = camera_rays(c2w.to(depth.dtype), intr.fx, intr.fy, intr.cx, intr.cy, uv)
    return o + d * depth.reshape(-1, 1)


def pull_push(rgb: torch.Tensor, weight: torch.Tensor, levels: int = 8) -> torch.Tensor:
    """Fill the pixels of rgb [H, W, C] whose weight [H, W] (0..1) is below 1 from the coarser levels of a
    weighted image pyramid (pull: 2x2 weighted means; push: each level's holes take the next coarser level's
    colour, bilinearly upsampled), Gortler et al. 1996's pull-push -> [H, W, C]. Pixels of weight 1 keep theirs."""
    img = (rgb * weight[..., None]).permute(2, 0, 1)[None]
    w = weight[None, None]
    pyramid = [(img, w)]
    for _ in range(levels):
        if min(img.shape[-2:]) < 2:
            break
        img, w = F.avg_pool2d(img, 2, ceil_mode=True), F.avg_pool2d(w, 2, ceil_mode=True)
        pyramid.append((img, w))
    colour = pyramid[-1][0] / pyramid[-1][1].clamp_min(1e-8)
    for img, w in reversed(pyramid[:-1]):
        up = F.interpolate(colour, size=img.shape[-2:], mode="bilinear", align_corners=False)
        known = w.clamp(0, 1)
        colour = img / w.clamp_min(1e-8) * known + up * (1 - known)
    return colour[0].permute(1, 2, 0)


@dataclass
class FrameMesh:
    """One source frame's pixels as a mesh: points [P, 3] (world, normalised), colours [P, 3], faces [T, 3]."""

    points: torch.Tensor
    colours: torch.Tensor
    faces: torch.Tensor


class BakedRenderer:
    """Views of a run drawn from its baked geometry (module docstring). sources: the run's `SourceFrames` (its
    held-out frames excluded for a score, as the textured render's are; its subject layer drawn where it has one,
    as the textured render draws it)."""

    def __init__(self, sources: SourceFrames, meshes: int = MESHES, edge_step: float = EDGE_STEP,
                 candidates: int = CANDIDATES):
        self.src, self.meshes, self.edge_step, self.candidates = sources, meshes, edge_step, candidates
        self._meshes = LRUCache(32)  # (frame, part) -> FrameMesh: a shot's views share their nearest frames

    @classmethod
    def of(cls, sources: SourceFrames) -> "BakedRenderer":
        """The renderer of `sources` at the defaults, made once and kept with them (its frames' meshes with it)."""
        if sources.baked is None:
            sources.baked = cls(sources)
        return sources.baked

    def _mesh(self, j: int, part: str) -> FrameMesh:
        """Frame j's static pixels (`part` "static") or moving ones ("moving") as a mesh, cached."""
        return self._meshes.get_or((j, part), lambda: self._make_mesh(j, part))

    def _make_mesh(self, j: int, part: str) -> FrameMesh:
        src = self.src
        g = src.gather([j])
        depth, moving = g.depth[0, 0], g.aux[0, 2] > 0.5
        valid = (static_pixels(depth, moving, src.cfg.mask_dilate_px) if part == "static" else
                 moving_pixels(depth, moving, self._subject(j, depth)))
        intr = src.meta.frame_intrinsics[j]
        colours = g.images[0]
        if colours.shape[-2:] != (intr.height, intr.width):
            colours = F.interpolate(g.images, size=(intr.height, intr.width), mode="area")[0]
        return FrameMesh(lift(depth, src.model.c2w[j], intr), colours.permute(1, 2, 0).reshape(-1, 3),
                         grid_triangles(valid, depth, self.edge_step))

    def _subject(self, j: int, like: torch.Tensor) -> torch.Tensor:
        """Frame j's subject as its layer draws it, a bool map shaped and placed as `like` [H, W] (none without a
        layer)."""
        layer = self.src.subject_layer
        if layer is None:
            return torch.zeros_like(like, dtype=torch.bool)
        alpha = np.load(layer.folder / SUBJECT / f"{self.src.meta.names[j]}.npz")["alpha"]
        return torch.from_numpy(alpha.astype(np.float32) > 0).to(like.device)

    def nearest_in_time(self, time: float) -> int:
        """The usable source frame nearest `time` (a held-out frame's time takes its neighbour's movers)."""
        times = np.asarray(self.src.meta.times)[self.src.usable]
        return self.src.usable[int(np.argmin(np.abs(times - time)))]

    @torch.no_grad()
    def render(self, c2w: torch.Tensor, intr: Intrinsics, time: float) -> dict[str, torch.Tensor]:
        """The view c2w [4, 4] (normalised) with camera `intr` at `time` in [0, 1] -> {"rgb": [H, W, 3] in [0, 1],
        "depth": [H, W] view-axis (normalised; inf where nothing was drawn), "covered": [H, W] bool}; with the
        sources' subject layer where they have one."""
        src = self.src
        n = self.nearest_in_time(time)
        row = torch.tensor([[intr.fx, intr.fy, intr.cx, intr.cy]], device=c2w.device)

        def draw(meshes: list[FrameMesh], holes: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
            """The meshes rasterised, each hidden by those before it in the list; with `holes` [H, W] (bool) only
            the triangles with a corner in them."""
            verts, faces, colours, rank, offset = [], [], [], [], 0
            for k, m in enumerate(meshes):
                uv, z = tx.project_into(m.points[None], c2w[None], row)
                f = m.faces
                if holes is not None:
                    col = uv[0, :, 0].floor().long().clamp(0, intr.width - 1)
                    line = uv[0, :, 1].floor().long().clamp(0, intr.height - 1)
                    f = f[holes[line, col][f].any(1)]
                verts.append(torch.cat([uv[0], z[0, :, None]], 1))
                faces.append(f + offset)
                colours.append(m.colours)
                rank.append(torch.full((len(f),), k, dtype=torch.long, device=c2w.device))
                offset += len(m.points)
            return rasterize(torch.cat(verts), torch.cat(faces), torch.cat(colours), intr.width, intr.height,
                             priority=torch.cat(rank))

        # each pixel's static surface is the nearest frame's that has one there: a piece of another frame's depth
        # off the surface does not hide it (on the studio set's held-out views 0.1-0.3 dB nearer the truth than
        # the nearest depth of all, docs/baked.md); the others are drawn only into the nearest one's holes
        nearest = [self._mesh(j, "static") for j in src.nearest(c2w, self.meshes)]
        image, zbuf = draw(nearest[:1])
        holes = ~torch.isfinite(zbuf)
        if len(nearest) > 1 and holes.any():
            grown = F.max_pool2d(holes[None, None].float(), 3, 1, 1)[0, 0] > 0
            more, more_z = draw(nearest[1:], grown)
            image = torch.where(holes[..., None], more, image)
            zbuf = torch.where(holes, more_z, zbuf)
        mover, mover_z = draw([self._mesh(n, "moving")])
        moving = mover_z < zbuf
        zbuf = torch.where(moving, mover_z, zbuf)
        image = torch.where(moving[..., None], mover, image)
        covered = torch.isfinite(zbuf)
        rgb = image.clone()
        static = torch.nonzero((covered & ~moving).reshape(-1)).squeeze(1)
        if static.numel():
            X = lift(torch.where(covered, zbuf, 0.0), c2w, intr)[static]
            texture = ViewTexture(src, c2w, intr.height, n, candidates=self.candidates)
            tex, conf = texture.colour_static(X)
            flat = rgb.reshape(-1, 3)
            flat[static] = conf[:, None] * tex + (1 - conf[:, None]) * flat[static]
        rgb = pull_push(rgb, covered.to(rgb.dtype))
        if src.subject_layer is not None:
            layer = src.subject_layer
            s_rgb, alpha, s_depth = layer.draw(c2w, intr, time, full=src.has_full_for(intr.height))
            rgb = composite(rgb, zbuf, s_rgb, alpha, s_depth, layer.cfg.occlusion_tolerance)
            zbuf = torch.where(alpha > 0.5, torch.minimum(zbuf, s_depth), zbuf)
        return {"rgb": rgb.clamp(0, 1), "depth": zbuf, "covered": covered}
