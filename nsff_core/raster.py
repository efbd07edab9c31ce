"""Triangle rasterisation in plain torch: a depth map's pixels as a mesh, drawn into another camera with a
z-buffer. What the subject layer (and any render of baked geometry) is drawn with.

Pixel convention as everywhere in the project: pixel (col, row) covers [col, col + 1) x [row, row + 1), its centre
at (col + 0.5, row + 0.5); a pixel is covered by a triangle when its centre is inside it (edges included).
Attributes are interpolated perspective-correctly (linear in screen space as a / z, divided by 1 / z).
"""
from __future__ import annotations

import torch

# a triangle spanning more pixels than this on a side is not drawn: at that magnification a depth map's 1-pixel
# quad is a stretched sheet across a depth step the mesh split missed, not a surface seen closer
MAX_TRIANGLE_PX = 8


def grid_triangles(valid: torch.Tensor, depth: torch.Tensor, max_step: float) -> torch.Tensor:
    """The mesh of a depth map's pixels: each 2x2 block of pixel centres makes two triangles, kept where all three
    corners are `valid` [H, W] (bool) and their depths [H, W] (> 0) differ by at most `max_step` of the smallest
    (a depth edge splits the mesh). -> faces [T, 3] (long): indices into the flattened H * W pixels."""
    H, W = valid.shape
    idx = torch.arange(H * W, device=valid.device).reshape(H, W)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]  # top-left, top-right, bottom-left, -right
    faces = torch.cat([torch.stack([a, b, c], -1).reshape(-1, 3), torch.stack([b, d, c], -1).reshape(-1, 3)])
    v, z = valid.reshape(-1), depth.reshape(-1)
    zf = z[faces]
    keep = v[faces].all(1) & (zf.min(1).values > 0) & (zf.max(1).values <= (1 + max_step) * zf.min(1).values)
    return faces[keep]


def rasterize(verts: torch.Tensor, faces: torch.Tensor, attrs: torch.Tensor, width: int, height: int,
              max_px: int = MAX_TRIANGLE_PX) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw triangles with a z-buffer. verts [V, 3]: (u, v) pixel coordinates and z the view-axis depth (> 0 in
    front of the camera); faces [T, 3] indices into verts; attrs [V, C] per-vertex values.
    -> (image [H, W, C]: the nearest triangle's interpolated attributes, 0 where none; z [H, W]: its depth, inf
    where none). Triangles behind the camera or larger than `max_px` pixels on a side are skipped."""
    dev, C = verts.device, attrs.shape[1]
    zbuf = torch.full((height * width,), float("inf"), device=dev, dtype=verts.dtype)
    image = torch.zeros(height * width, C, device=dev, dtype=attrs.dtype)
    tri = verts[faces]  # [T, 3, 3]
    in_front = (tri[..., 2] > 1e-9).all(1)
    lo = torch.floor(tri[..., :2].min(1).values - 0.5).long() + 1  # the first pixel whose centre may be inside
    hi = torch.floor(tri[..., :2].max(1).values - 0.5).long()  # the last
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
            (py < height) & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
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
