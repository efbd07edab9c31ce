"""Triangle rasterisation in plain torch: a depth map's pixels as a mesh, drawn into another camera with a
z-buffer. What the subject layer (and any render of baked geometry) is drawn with.

Pixel convention as everywhere in the project: pixel (col, row) covers [col, col + 1) x [row, row + 1), its centre
at (col + 0.5, row + 0.5); a pixel is covered by a triangle when its centre is inside it (edges included).
Attributes are interpolated perspective-correctly (linear in screen space as a / z, divided by 1 / z).
"""
from __future__ import annotations

import functools

import torch

# a triangle spanning more pixels than this on a side is not drawn: at that magnification a depth map's 1-pixel
# quad is a stretched sheet across a depth step the mesh split missed, not a surface seen closer
MAX_TRIANGLE_PX = 8
# a pixel centre this close outside a triangle (in barycentric weight) is on its edge, so covered: a centre on a
# shared vertex or edge (every pixel of a view from a source frame's own camera) is otherwise in no triangle
# wherever rounding puts it a hair outside each, a hole
EDGE_EPS = 1e-5
BOX_EPS = 1e-4  # likewise a centre this close (pixels) outside a triangle's box
_CHUNK = 1 << 22  # candidate pixels `rasterize` tries at once (bounds its memory: ~40 bytes each)


def grid_faces(height: int, width: int, device=None) -> torch.Tensor:
    """Every triangle of a height x width grid of pixel centres: each 2x2 block (top-left a, top-right b,
    bottom-left c, bottom-right d) makes (a, b, c) and (b, d, c); all the first kind row by row, then all the
    second -> faces [2 (H - 1) (W - 1), 3] (long): indices into the flattened H * W pixels. Made once a size and
    device (a shot's meshes share them): not to be written to."""
    return _grid_faces(height, width, torch.device(device or "cpu"))


@functools.lru_cache(maxsize=8)
def _grid_faces(height: int, width: int, device: torch.device) -> torch.Tensor:
    idx = torch.arange(height * width, device=device).reshape(height, width)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return torch.cat([torch.stack([a, b, c], -1).reshape(-1, 3), torch.stack([b, d, c], -1).reshape(-1, 3)])


def grid_kept(valid: torch.Tensor, depth: torch.Tensor, max_step: float) -> torch.Tensor:
    """Which of `grid_faces` a depth map's mesh keeps: those whose three corners are all `valid` [H, W] (bool) and
    whose depths [H, W] (> 0) differ by at most `max_step` of the smallest (a depth edge splits the mesh)
    -> [2 (H - 1) (W - 1)] bool."""
    def corners(x: torch.Tensor) -> tuple[torch.Tensor, ...]:  # each cell's a, b, c, d (`grid_faces`' names)
        return x[:-1, :-1], x[:-1, 1:], x[1:, :-1], x[1:, 1:]

    (va, vb, vc, vd), (za, zb, zc, zd) = corners(valid), corners(depth)

    def kept(v0, v1, v2, z0, z1, z2) -> torch.Tensor:
        lo, hi = torch.minimum(torch.minimum(z0, z1), z2), torch.maximum(torch.maximum(z0, z1), z2)
        return (v0 & v1 & v2 & (lo > 0) & (hi <= (1 + max_step) * lo)).reshape(-1)

    return torch.cat([kept(va, vb, vc, za, zb, zc), kept(vb, vd, vc, zb, zd, zc)])


def grid_triangles(valid: torch.Tensor, depth: torch.Tensor, max_step: float) -> torch.Tensor:
    """The mesh of a depth map's pixels: the `grid_faces` that `grid_kept` keeps -> faces [T, 3] (long)."""
    return grid_faces(*valid.shape, device=valid.device)[grid_kept(valid, depth, max_step)]


def merged_faces(height: int, width: int, kept: torch.Tensor) -> torch.Tensor:
    """The faces of a grid mesh with `kept` [2 (H - 1) (W - 1)] (`grid_kept`) of its `grid_faces`, each 2x2 block of
    cells whose 8 triangles are all kept drawn as 2 triangles over its corners instead (a smooth surface's quarter
    of the triangles, the mesh's edges as fine as before) -> faces [T, 3] (long)."""
    cells = (height - 1) * (width - 1)
    first, second = kept[:cells].reshape(height - 1, width - 1), kept[cells:].reshape(height - 1, width - 1)
    both = first & second
    bh, bw = (height - 1) // 2, (width - 1) // 2
    block = both[:2 * bh, :2 * bw].reshape(bh, 2, bw, 2).all(3).all(1)  # [bh, bw]
    merged = torch.zeros_like(both)  # the cells of the merged blocks
    merged[:2 * bh, :2 * bw] = block.repeat_interleave(2, 0).repeat_interleave(2, 1)
    faces = grid_faces(height, width, kept.device)
    keep_fine = kept & ~torch.cat([merged.reshape(-1), merged.reshape(-1)])
    idx = torch.arange(height * width, device=kept.device).reshape(height, width)
    a, b = idx[0:2 * bh:2, 0:2 * bw:2], idx[0:2 * bh:2, 2:2 * bw + 1:2]
    c, d = idx[2:2 * bh + 1:2, 0:2 * bw:2], idx[2:2 * bh + 1:2, 2:2 * bw + 1:2]
    coarse = torch.cat([torch.stack([a, b, c], -1)[block], torch.stack([b, d, c], -1)[block]])
    return torch.cat([faces[keep_fine], coarse])


def rasterize_reference(verts: torch.Tensor, faces: torch.Tensor, attrs: torch.Tensor, width: int, height: int,
                        max_px: int = MAX_TRIANGLE_PX) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw triangles with a z-buffer, the plain way: every triangle tried at every offset of the largest one's
    box (`rasterize` gives the same images faster). verts [V, 3]: (u, v) pixel coordinates and z the view-axis depth (> 0 in
    front of the camera); faces [T, 3] indices into verts; attrs [V, C] per-vertex values.
    -> (image [H, W, C]: the nearest triangle's interpolated attributes, 0 where none; z [H, W]: its depth, inf
    where none). Triangles behind the camera or larger than `max_px` pixels on a side are skipped."""
    dev, C = verts.device, attrs.shape[1]
    zbuf = torch.full((height * width,), float("inf"), device=dev, dtype=verts.dtype)
    image = torch.zeros(height * width, C, device=dev, dtype=attrs.dtype)
    tri = verts[faces]  # [T, 3, 3]
    in_front = (tri[..., 2] > 1e-9).all(1)
    lo = torch.ceil(tri[..., :2].min(1).values - 0.5 - BOX_EPS).long()  # the first pixel whose centre may be inside
    hi = torch.floor(tri[..., :2].max(1).values - 0.5 + BOX_EPS).long()  # the last
    span = hi - lo
    keep = in_front & (span.max(1).values < max_px) & (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & \
        (lo[:, 0] < width) & (lo[:, 1] < height)
    tri, lo, hi, faces = tri[keep], lo[keep], hi[keep], faces[keep]
    if not len(faces):
        return image.reshape(height, width, C), zbuf.reshape(height, width)
    extent = int((hi - lo).max().item()) + 1
    (x0, y0), (x1, y1), (x2, y2) = tri[:, 0, :2].T, tri[:, 1, :2].T, tri[:, 2, :2].T
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ok_area = area.abs() > 1e-12
    inv_z = 1.0 / tri[..., 2]  # [T, 3]
    attr_z = attrs[faces] * inv_z[..., None]  # [T, 3, C]

    def candidates(dx: int, dy: int):
        """The pixels at offset (dx, dy) from each triangle's first one that it covers: (triangles, pixels, z,
        barycentric weights [n, 3])."""
        px, py = lo[:, 0] + dx, lo[:, 1] + dy
        cx, cy = px.to(tri.dtype) + 0.5, py.to(tri.dtype) + 0.5
        w0 = ((x1 - cx) * (y2 - cy) - (x2 - cx) * (y1 - cy)) / area  # edge functions over the signed area
        w1 = ((x2 - cx) * (y0 - cy) - (x0 - cx) * (y2 - cy)) / area
        w2 = 1.0 - w0 - w1
        inside = ok_area & (px <= hi[:, 0]) & (py <= hi[:, 1]) & (px >= 0) & (py >= 0) & (px < width) & \
            (py < height) & (w0 >= -EDGE_EPS) & (w1 >= -EDGE_EPS) & (w2 >= -EDGE_EPS)
        t = torch.nonzero(inside).squeeze(1)
        w = torch.stack([w0[t], w1[t], w2[t]], -1)
        z = 1.0 / (w * inv_z[t]).sum(-1)
        return t, py[t] * width + px[t], z, w

    offsets = [(dx, dy) for dy in range(extent) for dx in range(extent)]
    for dx, dy in offsets:  # the nearest depth at each pixel
        _, pix, z, _ = candidates(dx, dy)
        zbuf.scatter_reduce_(0, pix, z, "amin")
    for dx, dy in offsets:  # then the attributes of the triangle that gave it
        t, pix, z, w = candidates(dx, dy)
        win = z <= zbuf[pix]
        t, pix, z, w = t[win], pix[win], z[win], w[win]
        image[pix] = z[:, None] * (w[..., None] * attr_z[t]).sum(1)
    return image.reshape(height, width, C), zbuf.reshape(height, width)


def gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """table [N, C] at index [...] (long) -> [..., C]: `table[index]` by one `index_select` (advanced indexing of a
    2-D table is ~5x slower on the CPU)."""
    return table.index_select(0, index.reshape(-1)).reshape(*index.shape, table.shape[1])


def rasterize(verts: torch.Tensor, faces: torch.Tensor, attrs: torch.Tensor, width: int, height: int,
              max_px: int = MAX_TRIANGLE_PX, priority: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """`rasterize_reference`'s images (same arguments, same result), faster: every pixel of every triangle's box
    tried at once (a depth map's mesh has small triangles: few pixels each), each triangle's edge functions set up
    once, and the covered pixels found for the z-buffer kept for the attributes' pass. `priority` [T] (long, >= 0;
    optional): a triangle of lower priority hides one of higher at a pixel whatever their depths, as if each
    priority were drawn in turn into the pixels the earlier left empty."""
    dev, C = verts.device, attrs.shape[1]
    image = torch.zeros(height * width, C, device=dev, dtype=attrs.dtype)
    tri = gather_rows(verts, faces)
    in_front = (tri[..., 2] > 1e-9).all(1)
    lo = torch.ceil(tri[..., :2].min(1).values - 0.5 - BOX_EPS).long()  # a centre on the box's edge is in it
    hi = torch.floor(tri[..., :2].max(1).values - 0.5 + BOX_EPS).long()
    span = (hi - lo).max(1).values
    keep = in_front & (span < max_px) & (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < width) & (lo[:, 1] < height)
    # each box cut to the image (no pixel outside it is drawn): its pixels need no test of the image's bounds
    lo = torch.maximum(lo, torch.zeros_like(lo))
    hi = torch.minimum(hi, torch.tensor([width - 1, height - 1], device=dev))
    order = torch.nonzero(keep).squeeze(1)
    tri, lo, hi, faces = (x.index_select(0, order) for x in (tri, lo, hi, faces))
    if not len(faces):
        return image.reshape(height, width, C), torch.full((height, width), float("inf"), device=dev,
                                                           dtype=verts.dtype)
    # the depth test's key: the depth, behind every depth of a lower priority (float64: exact for depths < 1e6);
    # without priorities (or with one for all) the depth itself, in the vertices' own precision
    if priority is not None and bool((priority != priority[0]).any()):
        rank, key_type = priority.index_select(0, order).double() * 1e6, torch.float64
    else:
        rank, key_type = None, verts.dtype
    zbuf = torch.full((height * width,), float("inf"), device=dev, dtype=key_type)
    (x0, y0), (x1, y1), (x2, y2) = tri[:, 0, :2].T, tri[:, 1, :2].T, tri[:, 2, :2].T
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ok_area = area.abs() > 1e-12
    area = torch.where(ok_area, area, torch.ones_like(area))
    # w0 = a0 + b0 cx + c0 cy (the edge function of the edge 1-2 over the signed area), likewise w1 (edge 2-0)
    a0, b0, c0 = (x1 * y2 - x2 * y1) / area, (y1 - y2) / area, (x2 - x1) / area
    a1, b1, c1 = (x2 * y0 - x0 * y2) / area, (y2 - y0) / area, (x0 - x2) / area
    inv_z = 1.0 / tri[..., 2]
    # each triangle's constants as one row of one table: a candidate's are one row gather (7x faster on the CPU
    # than gathering each column)
    setup = torch.stack([a0, b0, c0, a1, b1, c1, inv_z[:, 0], inv_z[:, 1], inv_z[:, 2]], 1)
    # every pixel of every triangle's box at once (no loop over offsets), in chunks of at most CHUNK candidates
    size = (hi - lo + 1).clamp_min(0)
    counts = torch.where(ok_area, size[:, 0] * size[:, 1], torch.zeros_like(size[:, 0]))
    ends = torch.cumsum(counts, 0)
    box_at = torch.stack([lo[:, 0], lo[:, 1], size[:, 0]], 1)
    found, first = [], 0
    while first < len(counts):
        before = int(ends[first] - counts[first])  # the candidates of the triangles before this chunk
        last = max(int(torch.searchsorted(ends, before + _CHUNK, right=True)), first + 1)
        n = counts[first:last]
        t = torch.repeat_interleave(torch.arange(first, last, device=dev), n)
        local = torch.arange(len(t), device=dev) - torch.repeat_interleave(ends[first:last] - n - before, n)
        box = box_at.index_select(0, t)  # [n, 3]: first column, first row, width
        px, py = box[:, 0] + local % box[:, 2], box[:, 1] + local // box[:, 2]
        s = setup.index_select(0, t)
        cx, cy = px.to(tri.dtype) + 0.5, py.to(tri.dtype) + 0.5
        w0 = s[:, 0] + s[:, 1] * cx + s[:, 2] * cy
        w1 = s[:, 3] + s[:, 4] * cx + s[:, 5] * cy
        inside = torch.nonzero((w0 >= -EDGE_EPS) & (w1 >= -EDGE_EPS) & (1.0 - w0 - w1 >= -EDGE_EPS)).squeeze(1)
        t, pix, w0, w1, s = (x.index_select(0, inside) for x in (t, py * width + px, w0, w1, s))
        z = 1.0 / (w0 * s[:, 6] + w1 * s[:, 7] + (1.0 - w0 - w1) * s[:, 8])
        key = z if rank is None else z.double() + rank.index_select(0, t)
        zbuf.scatter_reduce_(0, pix, key, "amin")
        found.append((t, pix, key))
        first = last
    t, pix, key = (torch.cat(x) for x in zip(*found))
    win = torch.nonzero(key <= zbuf.index_select(0, pix)).squeeze(1)
    t, pix = t.index_select(0, win), pix.index_select(0, win)
    # the winners' barycentric weights and depths again: fewer than the candidates kept
    s = setup.index_select(0, t)
    cx, cy = (pix % width).to(tri.dtype) + 0.5, (pix // width).to(tri.dtype) + 0.5
    w0 = s[:, 0] + s[:, 1] * cx + s[:, 2] * cy
    w1 = s[:, 3] + s[:, 4] * cx + s[:, 5] * cy
    w = torch.stack([w0, w1, 1.0 - w0 - w1], -1) * s[:, 6:9]  # [n, 3]: perspective-correct, before 1 / z
    z = 1.0 / w.sum(-1)
    corner = gather_rows(attrs, faces.index_select(0, t))  # [n, 3, C]
    image.index_copy_(0, pix, z[:, None] * (w[..., None] * corner).sum(1))
    depth = torch.full((height * width,), float("inf"), device=dev, dtype=verts.dtype)
    depth.index_copy_(0, pix, z)
    return image.reshape(height, width, C), depth.reshape(height, width)
