"""The rasterised render's parts (issue 49) against numbers worked by hand or computed independently: the fast
rasteriser against the plain reference, pull-push hole filling, lifting pixels, the rasteriser's priorities (which
frame's mesh gives a pixel its surface). The render of a trained run is tested in tests/test_training.py."""
from __future__ import annotations

import numpy as np
import torch

from nsff_core.baked_render import lift, pull_push
from nsff_core.cameras import Intrinsics, look_at
from nsff_core.raster import grid_faces, grid_kept, grid_triangles, merged_faces, rasterize, rasterize_reference
from nsff_core.texturing import project_into

INTR = Intrinsics(fx=40.0, fy=40.0, cx=24.0, cy=16.0, width=48, height=32)


def _row(intr: Intrinsics) -> torch.Tensor:
    return torch.tensor([[intr.fx, intr.fy, intr.cx, intr.cy]], dtype=torch.float64)


def test_the_fast_rasteriser_draws_what_the_reference_does():
    """A bumpy depth map's mesh (split at its steps) seen from a camera beside it, at twice the size (triangles of
    1-4 px), and a few large random triangles over it: the same image and depths from both."""
    rng = np.random.default_rng(3)
    depth = 2.0 + 0.3 * np.sin(np.arange(32)[:, None] / 3.0) * np.cos(np.arange(48)[None] / 5.0)
    depth[10:20, 15:30] -= 0.8  # a box in front: a depth step the mesh splits at
    d = torch.from_numpy(depth)
    c2w = torch.from_numpy(np.eye(4))
    points = lift(d, c2w, INTR)
    faces = grid_triangles(torch.ones(32, 48, dtype=torch.bool), d, 0.1)
    view = torch.from_numpy(look_at(np.array([0.4, 0.1, 0.3]), np.array([0.0, 0.0, -2.0])))
    big = Intrinsics(fx=80.0, fy=80.0, cx=48.0, cy=32.0, width=96, height=64)
    uv, z = project_into(points[None], view[None], _row(big))
    verts = torch.cat([uv[0], z[0, :, None]], 1)
    extra = torch.from_numpy(np.c_[rng.uniform(0, 96, (9, 1)), rng.uniform(0, 64, (9, 1)), rng.uniform(1, 3, (9, 1))])
    verts = torch.cat([verts, extra])
    faces = torch.cat([faces, torch.arange(len(points), len(points) + 9).reshape(3, 3)])
    attrs = torch.from_numpy(rng.uniform(0, 1, (len(verts), 3)))
    fast, fast_z = rasterize(verts, faces, attrs, 96, 64)
    ref, ref_z = rasterize_reference(verts, faces, attrs, 96, 64)
    assert torch.isfinite(ref_z).sum() > 3000
    assert torch.equal(torch.isfinite(fast_z), torch.isfinite(ref_z))
    drawn = torch.isfinite(ref_z)
    assert torch.allclose(fast_z[drawn], ref_z[drawn], atol=1e-12)
    # where two triangles meet at a pixel at one depth either may give it: the same value along a shared edge
    assert torch.allclose(fast[drawn], ref[drawn], atol=1e-9)


def test_the_kept_faces_are_those_whose_corners_are_valid_and_near_in_depth():
    """`grid_kept` on a random grid (invalid pixels, a zero depth, steps across the bound) against its definition
    face by face over `grid_faces`' corners; and by hand on a 2x2 grid: one cell, its faces (0, 1, 2) and
    (1, 3, 2), the first split off by a depth step at pixel 0, the second kept."""
    rng = np.random.default_rng(5)
    valid = torch.from_numpy(rng.uniform(size=(7, 9)) > 0.15)
    depth = torch.from_numpy(rng.choice([1.0, 1.05, 1.3, 2.0], size=(7, 9)))
    depth[3, 4] = 0.0
    kept = grid_kept(valid, depth, 0.1)
    want = []
    for f in grid_faces(7, 9).tolist():
        z = [float(depth.reshape(-1)[i]) for i in f]
        want.append(all(bool(valid.reshape(-1)[i]) for i in f) and min(z) > 0 and max(z) <= 1.1 * min(z))
    assert kept.tolist() == want and 0 < sum(want) < len(want)
    assert grid_kept(torch.ones(2, 2, dtype=torch.bool), torch.tensor([[1.5, 1.0], [1.0, 1.05]]), 0.1).tolist() == \
        [False, True]


def test_a_merged_mesh_draws_each_whole_block_of_cells_as_two_triangles():
    """On a 5x5 grid with every face kept, the 4 blocks of 2x2 cells are 2 triangles each over their corners
    (worked by hand: block (0, 0) has corners 0, 2, 10, 12). With corner 24 unknown the last block keeps its 7
    faces as they are, the other 3 blocks are merged: 7 + 6 faces."""
    full = grid_kept(torch.ones(5, 5, dtype=torch.bool), torch.ones(5, 5), 0.1)
    assert sorted(map(tuple, merged_faces(5, 5, full).tolist())) == sorted(
        [(0, 2, 10), (2, 12, 10), (2, 4, 12), (4, 14, 12), (10, 12, 20), (12, 22, 20), (12, 14, 22), (14, 24, 22)])
    valid = torch.ones(5, 5, dtype=torch.bool)
    valid[4, 4] = False
    kept = grid_kept(valid, torch.ones(5, 5), 0.1)
    faces = merged_faces(5, 5, kept)
    fine = grid_faces(5, 5)[kept]
    last_block = [f for f in fine.tolist() if all(v // 5 >= 2 and v % 5 >= 2 for v in f)]
    assert len(last_block) == 7 and len(faces) == 13
    assert all(f in faces.tolist() for f in last_block)
    # an odd grid's last row and column of cells, in no block, stay as they are: 4x4 -> 1 block + 10 faces
    assert len(merged_faces(4, 4, grid_kept(torch.ones(4, 4, dtype=torch.bool), torch.ones(4, 4), 0.1))) == 12


def test_a_merged_plane_draws_what_its_every_face_does():
    """A tilted plane's depth map with a hole, seen from a camera beside it: its merged mesh covers the pixels and
    gives the depths of its full mesh (a plane's pixel row lifts to a straight line, so a merged block's edge passes
    through the vertices its finer neighbours keep: no crack), with about a quarter of the triangles."""
    v, u = np.mgrid[0:32, 0:48]
    depth = torch.from_numpy(1.0 / (0.5 + 0.004 * u + 0.002 * v))  # a plane: 1 / depth is affine in the pixel
    valid = torch.ones(32, 48, dtype=torch.bool)
    valid[12:17, 20:27] = False
    kept = grid_kept(valid, depth, 0.1)
    points = lift(depth, torch.from_numpy(np.eye(4)), INTR)
    view = torch.from_numpy(look_at(np.array([0.3, -0.1, 0.2]), np.array([0.0, 0.0, -1.8])))
    uv, z = project_into(points[None], view[None], _row(INTR))
    verts = torch.cat([uv[0], z[0, :, None]], 1)
    attrs = torch.zeros(len(verts), 1, dtype=torch.float64)
    merged = merged_faces(32, 48, kept)
    whole = grid_faces(32, 48)[kept]
    assert len(merged) < 0.35 * len(whole)
    _, z_merged = rasterize(verts, merged, attrs, 48, 32)
    _, z_whole = rasterize(verts, whole, attrs, 48, 32)
    drawn = torch.isfinite(z_whole)
    assert drawn.sum() > 800 and torch.equal(torch.isfinite(z_merged), drawn)
    assert torch.allclose(z_merged[drawn], z_whole[drawn], rtol=1e-9)


def test_pull_push_fills_holes_from_around_them():
    """A 2x2 image with one hole: the hole takes the mean of the other three (the one coarser level), the known
    pixels keep theirs. A single known pixel in a 4x4 image colours all of it. A weight of 1 everywhere changes
    nothing."""
    rgb = torch.tensor([[[0.9, 0, 0], [0, 0.6, 0]], [[0, 0, 0.3], [1.0, 1.0, 1.0]]])
    w = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    out = pull_push(rgb, w)
    assert torch.allclose(out[1, 1], torch.tensor([0.3, 0.2, 0.1]))
    assert torch.allclose(out[w > 0], rgb[w > 0])
    one = torch.zeros(4, 4, 3)
    one[2, 1] = torch.tensor([0.2, 0.4, 0.8])
    mask = torch.zeros(4, 4)
    mask[2, 1] = 1
    assert torch.allclose(pull_push(one, mask), torch.tensor([0.2, 0.4, 0.8]).expand(4, 4, 3))
    full = torch.rand(5, 7, 3)
    assert torch.allclose(pull_push(full, torch.ones(5, 7)), full)


def test_lifted_pixels_project_back_to_their_centres():
    """Pixel centres lifted at their depths from a turned camera land where the pinhole puts them: back at the
    centres at those depths; the identity camera's pixel (col 30, row 4) at depth 2 is ((30.5 - 24) / 40 * 2,
    -(4.5 - 16) / 40 * 2, -2)."""
    depth = torch.rand(32, 48, dtype=torch.float64) + 1.0
    c2w = torch.from_numpy(look_at(np.array([1.0, 0.5, 2.0]), np.array([0.0, 0.0, -1.0])))
    uv, z = project_into(lift(depth, c2w, INTR)[None], c2w[None], _row(INTR))
    v, u = torch.meshgrid(torch.arange(32), torch.arange(48), indexing="ij")
    assert torch.allclose(uv[0], torch.stack([u, v], -1).reshape(-1, 2).double() + 0.5, atol=1e-9)
    assert torch.allclose(z[0], depth.reshape(-1), atol=1e-12)
    flat = lift(torch.full((32, 48), 2.0, dtype=torch.float64), torch.eye(4, dtype=torch.float64), INTR)
    assert torch.allclose(flat[4 * 48 + 30], torch.tensor([0.325, 0.575, -2.0], dtype=torch.float64))


def test_a_lower_priority_hides_a_higher_one_whatever_their_depths():
    """Two triangles over the same pixels, the far one (depth 3) of priority 0, the near one (depth 1) of
    priority 1: the far one is drawn where both are, the near one where only it is; without priorities the near
    one wins."""
    verts = torch.tensor([[0, 0, 3], [4, 0, 3], [0, 4, 3], [0, 0, 1], [8, 0, 1], [0, 8, 1]], dtype=torch.float64)
    faces, attrs = torch.tensor([[0, 1, 2], [3, 4, 5]]), torch.tensor([[3.0]] * 3 + [[1.0]] * 3, dtype=torch.float64)
    img, z = rasterize(verts, faces, attrs, 8, 8, priority=torch.tensor([0, 1]))
    assert z[1, 1] == 3 and img[1, 1, 0] == 3 and z[5, 1] == 1 and img[5, 1, 0] == 1
    img, z = rasterize(verts, faces, attrs, 8, 8)
    assert z[1, 1] == 1 and img[1, 1, 0] == 1


def test_a_frames_mesh_seen_from_its_own_camera_covers_every_pixel_with_its_own_colour():
    """Every pixel centre of a view from the frame's own camera lies on a vertex of its mesh, shared by up to six
    triangles: each is covered (none lost to rounding a hair outside all of them, nor to a box that starts a pixel
    late) and takes exactly its own pixel's colour, in both rasterisers."""
    rng = np.random.default_rng(5)
    depth = torch.from_numpy(2.0 + 0.2 * rng.random((32, 48)))
    c2w = torch.from_numpy(look_at(np.array([0.3, -0.2, 0.5]), np.array([0.0, 0.0, -2.0])))
    points = lift(depth, c2w, INTR)
    faces = grid_triangles(torch.ones(32, 48, dtype=torch.bool), depth, 1.0)
    uv, z = project_into(points[None], c2w[None], _row(INTR))
    verts = torch.cat([uv[0], z[0, :, None]], 1)
    colours = torch.from_numpy(rng.random((32 * 48, 3)))
    for draw in (rasterize, rasterize_reference):
        image, zbuf = draw(verts, faces, colours, 48, 32)
        assert torch.isfinite(zbuf).all(), (draw.__name__, int((~torch.isfinite(zbuf)).sum()))
        assert torch.allclose(image.reshape(-1, 3), colours, atol=1e-6), draw.__name__
