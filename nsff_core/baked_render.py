"""Renders of a run's baked geometry by rasterisation (issue 49): no field is queried.

A trained run's geometry is already baked beside its source frames: each frame's depth map (sources/maps, the
fields' own render of the frame) and the subject layer (sources/subject). A view at time t is drawn from them:

    static    the depth maps of the `meshes` source frames nearest the view in viewing direction, each as a
              triangle mesh of its static pixels (outside its grown motion mask; split at depth steps over
              `edge_step`; each 2x2 block of whole cells as 2 triangles, `raster.merged_faces`), rasterised with one
              z-buffer; each pixel's surface point is coloured as the ray-marched
              textured render colours its static layer (`sources.ViewTexture.colour_static`: unstructured-lumigraph
              weights over the nearest sources that see the point), the mesh's own frame's colour where none does
    movers    the frame nearest t: its moving pixels (its motion mask) as a mesh at its depth, in its own colours
              (each mesh is textured from its frame: at the clip's own size where the view is larger than the
              working frames), in the same z-buffer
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
from nsff_core.raster import gather_rows, grid_kept, grid_triangles, merged_faces, rasterize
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
    """One source frame's pixels as a mesh: points [P, 3] (world, normalised), uv [P, 2] (where each lies in the
    frame, pixels of its working size: the mesh is textured from the frame), faces [T, 3]."""

    frame: int
    points: torch.Tensor
    uv: torch.Tensor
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
        depth, aux = src.maps(j)
        depth, moving = depth[0], aux[2] > 0.5
        valid = (static_pixels(depth, moving, src.cfg.mask_dilate_px) if part == "static" else
                 moving_pixels(depth, moving, self._subject(j, depth)))
        intr = src.meta.frame_intrinsics[j]
        uv = pixel_centres(intr.width, intr.height, depth.device).to(depth.dtype)
        uv = uv * uv.new_tensor([src.width / intr.width, src.height / intr.height])  # at the sources' size
        faces = (merged_faces(intr.height, intr.width, grid_kept(valid, depth, self.edge_step)) if part == "static"
                 else grid_triangles(valid, depth, self.edge_step))
        return FrameMesh(j, lift(depth, src.model.c2w[j], intr), uv, faces)

    def _own_colours(self, drawn: torch.Tensor, meshes: list[FrameMesh], full: bool) -> torch.Tensor:
        """Pixels `draw` drew, drawn [P, 3] (each one's place (u, v) in its mesh's frame and the mesh's index in
        `meshes`), coloured from those frames (at the clip's own size with `full`) -> [P, 3]."""
        out = torch.zeros_like(drawn)
        which = drawn[:, 2].round().long()
        for k, m in enumerate(meshes):
            sel = torch.nonzero(which == k).squeeze(1)
            if sel.numel():
                image = self.src.image(m.frame, full)[None]
                uv = drawn.index_select(0, sel)[None, :, :2]
                out[sel] = tx.sample_maps(image, uv, self.src.width, self.src.height)[0]
        return out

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
        full = src.has_full_for(intr.height)
        row = torch.tensor([[intr.fx, intr.fy, intr.cx, intr.cy]], device=c2w.device)

        def draw(meshes: list[FrameMesh], first: int = 0, holes: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
            """The meshes rasterised, each hidden by those before it in the list; with `holes` [H, W] (bool) only
            the triangles with a corner in them -> (each pixel's place (u, v) in its mesh's frame and first + the
            mesh's index in the list [H * W, 3], depth [H, W])."""
            verts, faces, attrs, rank, offset = [], [], [], [], 0
            for k, m in enumerate(meshes):
                uv, z = tx.project_into(m.points[None], c2w[None], row)
                f = m.faces
                if holes is not None:
                    at = uv[0].floor().long()
                    at = at[:, 1].clamp(0, intr.height - 1) * intr.width + at[:, 0].clamp(0, intr.width - 1)
                    near_hole = holes.reshape(-1).index_select(0, at)
                    f = f.index_select(0, torch.nonzero(gather_rows(near_hole[:, None], f).any(1)[..., 0]).squeeze(1))
                verts.append(torch.cat([uv[0], z[0, :, None]], 1))
                faces.append(f + offset)
                attrs.append(torch.cat([m.uv, torch.full_like(m.uv[:, :1], first + k)], 1))
                rank.append(torch.full((len(f),), k, dtype=torch.long, device=c2w.device))
                offset += len(m.points)
            drawn, z = rasterize(torch.cat(verts), torch.cat(faces), torch.cat(attrs), intr.width, intr.height,
                                 priority=torch.cat(rank))
            return drawn.reshape(-1, 3), z

        # each pixel's static surface is the nearest frame's that has one there: a piece of another frame's depth
        # off the surface does not hide it (on the studio set's held-out views 0.1-0.3 dB nearer the truth than
        # the nearest depth of all, docs/baked.md); the others are drawn only into the nearest one's holes
        meshes = [self._mesh(j, "static") for j in src.nearest(c2w, self.meshes)]
        drawn, zbuf = draw(meshes[:1])
        holes = ~torch.isfinite(zbuf)
        if len(meshes) > 1 and holes.any():
            grown = F.max_pool2d(holes[None, None].float(), 3, 1, 1)[0, 0] > 0
            more, more_z = draw(meshes[1:], 1, grown)
            drawn = torch.where(holes.reshape(-1, 1), more, drawn)
            zbuf = torch.where(holes, more_z, zbuf)
        meshes.append(self._mesh(n, "moving"))
        mover, mover_z = draw(meshes[-1:], len(meshes) - 1)
        moving = mover_z < zbuf
        zbuf = torch.where(moving, mover_z, zbuf)
        drawn = torch.where(moving.reshape(-1, 1), mover, drawn)
        covered = torch.isfinite(zbuf)
        # each static pixel's colour from the sources that see its surface point, in the share of the weight that
        # does; the rest (movers, what no source sees) the drawn mesh's own frame's colour there
        rgb = torch.zeros(intr.height * intr.width, 3, device=c2w.device)
        own = covered.reshape(-1).clone()
        static = torch.nonzero((covered & ~moving).reshape(-1)).squeeze(1)
        if static.numel():
            X = lift(torch.where(covered, zbuf, 0.0), c2w, intr).index_select(0, static)
            texture = ViewTexture(src, c2w, intr.height, n, candidates=self.candidates)
            tex, conf = texture.colour_static(X)
            rgb[static] = conf[:, None] * tex
            own[static[conf >= 1]] = False
        mixed = torch.nonzero(own).squeeze(1)
        if mixed.numel():
            weight = torch.ones(intr.height * intr.width, device=c2w.device)
            if static.numel():
                weight[static] = 1 - conf
            rgb[mixed] += weight[mixed, None] * self._own_colours(drawn.index_select(0, mixed), meshes, full)
        rgb = pull_push(rgb.reshape(intr.height, intr.width, 3), covered.to(rgb.dtype))
        if src.subject_layer is not None:
            layer = src.subject_layer
            s_rgb, alpha, s_depth = layer.draw(c2w, intr, time, full=full)
            rgb = composite(rgb, zbuf, s_rgb, alpha, s_depth, layer.cfg.occlusion_tolerance)
            zbuf = torch.where(alpha > 0.5, torch.minimum(zbuf, s_depth), zbuf)
        return {"rgb": rgb.clamp(0, 1), "depth": zbuf, "covered": covered}
