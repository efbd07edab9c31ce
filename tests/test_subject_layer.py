"""The subject layer's parts against numbers worked by hand or computed independently: the rasteriser, the
mesh split, the bulge, the placement cues and their combination, the subjects' masks, and a sphere's layer baked
from cameras around it and drawn at a new pose."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from nsff_core.cameras import Intrinsics, look_at, pixel_rays
from nsff_core.config import SubjectConfig
from nsff_core.files import write_json
from nsff_core.images import write_mask, write_rgb
from nsff_core.raster import grid_triangles, rasterize
from nsff_core.subject import placement as pl
from nsff_core.subject.layer import SILHOUETTES, SubjectLayer, bake_subject, composite, soft_alpha
from nsff_core.subject.masks import components, fill_holes
from nsff_core.subject.shape import bulge


def _raster(verts, faces, attrs, w=8, h=8):
    return rasterize(torch.tensor(verts, dtype=torch.float64), torch.tensor(faces), torch.tensor(attrs,
                     dtype=torch.float64), w, h)


def test_a_triangle_covers_the_pixels_whose_centres_it_holds():
    # (0,0), (4,0), (0,4): centre (x + 0.5, y + 0.5) inside where x + y + 1 <= 4, so x + y <= 3: 4+3+2+1 = 10
    # pixels; an attribute equal to u at the corners is u at each centre
    img, z = _raster([[0, 0, 2], [4, 0, 2], [0, 4, 2]], [[0, 1, 2]], [[0.0], [4.0], [0.0]])
    covered = torch.isfinite(z)
    assert covered.sum() == 10
    assert all(bool(covered[y, x]) == (x + y <= 3) for y in range(8) for x in range(8))
    assert img[1, 2, 0].item() == pytest.approx(2.5) and img[0, 0, 0].item() == pytest.approx(0.5)
    assert z[covered].eq(2).all() and img[~covered].eq(0).all()


def test_the_nearer_triangle_wins_and_triangles_behind_or_too_big_are_not_drawn():
    near = [[0, 0, 1], [8, 0, 1], [0, 8, 1]]
    far = [[0, 0, 3], [8, 0, 3], [0, 8, 3]]
    img, z = _raster(far + near, [[0, 1, 2], [3, 4, 5]], [[3.0]] * 3 + [[1.0]] * 3)
    assert img[0, 0, 0].item() == 1.0 and z[0, 0].item() == 1.0
    img, z = _raster([[0, 0, 1], [9, 0, 1], [0, 9, 1]], [[0, 1, 2]], [[1.0]] * 3, w=12, h=12)
    assert torch.isinf(z).all()  # 9 pixels on a side, over MAX_TRIANGLE_PX
    img, z = _raster([[0, 0, -1], [4, 0, 2], [0, 4, 2]], [[0, 1, 2]], [[1.0]] * 3)
    assert torch.isinf(z).all()


def test_attributes_are_interpolated_perspective_correctly():
    """A triangle in 3D seen by a pinhole: at each covered pixel the depth and an attribute (the corners' x in
    3D) equal those of the point where the pixel's ray meets the triangle's plane (computed here by ray-plane
    intersection, not by the rasteriser's formula)."""
    f, cx, cy = 7.0, 0.0, 0.0
    P = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 3.0], [0.0, 1.0, 1.0]])  # camera frame, +z forward
    uv = P[:, :2] / P[:, 2:] * f + [cx, cy]
    img, z = _raster(np.c_[uv, P[:, 2]], [[0, 1, 2]], P[:, :1], w=8, h=8)
    normal = np.cross(P[1] - P[0], P[2] - P[0])
    checked = 0
    for y in range(8):
        for x in range(8):
            if not torch.isfinite(z[y, x]):
                continue
            d = np.array([(x + 0.5 - cx) / f, (y + 0.5 - cy) / f, 1.0])
            s = (normal @ P[0]) / (normal @ d)
            assert z[y, x].item() == pytest.approx(s, rel=1e-9)
            assert img[y, x, 0].item() == pytest.approx(s * d[0], rel=1e-9)
            checked += 1
    assert checked >= 10
    # interpolating the depth linearly on the screen would be off here (so the check above can fail): at the
    # pixel centre (3.5, 0.5), by the screen barycentrics of the corners (0, 0), (4.67, 0), (0, 7)
    lin = np.linalg.solve(np.c_[uv, np.ones(3)].T, [3.5, 0.5, 1.0]) @ P[:, 2]
    assert abs(lin - z[0, 3].item()) > 0.1 * z[0, 3].item()


def test_the_mesh_is_split_at_depth_steps():
    # 3x3 pixels, the right column 20% deeper: 4 quads, 8 triangles; the 2 quads across the step (4 triangles) go
    depth = torch.tensor([[1.0, 1.0, 1.2]] * 3)
    faces = grid_triangles(torch.ones(3, 3, dtype=torch.bool), depth, max_step=0.1)
    assert len(faces) == 4 and (faces % 3 != 2).all()
    assert len(grid_triangles(torch.ones(3, 3, dtype=torch.bool), depth, max_step=0.25)) == 8
    valid = torch.ones(3, 3, dtype=torch.bool)
    valid[0, 0] = False  # the top-left quad loses the triangle with that corner only
    assert len(grid_triangles(valid, torch.ones(3, 3), 0.1)) == 7


def test_a_discs_bulge_is_a_sphere():
    """A disc of radius 30 px at depth 10 seen with f = 100 is a sphere of radius 3: 3 in front of its centre
    plane at the middle, 3 sqrt(1 - 0.5^2) = 2.598 half way out."""
    yy, xx = np.mgrid[0:101, 0:101] + 0.5
    disc = (xx - 50.5) ** 2 + (yy - 50.5) ** 2 <= 30 ** 2
    b = bulge(disc, 10.0, 100.0)
    assert b[50, 50] == pytest.approx(3.0, abs=0.02)
    assert b[50, 65] == pytest.approx(3 * np.sqrt(1 - 0.25), abs=0.05)
    assert b[~disc].max() == 0
    assert bulge(disc, 20.0, 100.0)[50, 50] == pytest.approx(6.0, abs=0.04)  # the radius scales with the depth


def _ring_of_cameras(target, n=7, degrees=20.0, radius=5.0):
    return np.stack([look_at(target + radius * np.array([np.sin(a), 0.1, np.cos(a)]), target)
                     for a in np.radians(np.linspace(-degrees / 2, degrees / 2, n))])


def test_the_fixation_point_of_cameras_aimed_at_a_point_is_that_point():
    target = np.array([0.3, -0.2, -5.0])
    cams = _ring_of_cameras(target)
    cue = pl.fixation_cue(cams, 3, lambda X: True, 0.0)
    # every camera is sqrt(5^2 + 0.5^2) from the target, looking at it
    assert cue.depth == pytest.approx(np.sqrt(25.25), rel=1e-9)
    assert cue.spread == pytest.approx(pl.MIN_SPREAD * np.sqrt(25.25))
    assert pl.fixation_cue(cams, 3, lambda X: False, 0.0) is None  # not on the subject: no cue


def test_a_point_moving_at_constant_velocity_is_placed_by_its_track():
    cams = _ring_of_cameras(np.array([0.0, 0.0, -5.0]))
    X0, V, t = np.array([0.5, -0.5, -3.4]), np.array([1.0, 0.2, 0.3]), np.linspace(-0.1, 0.1, 7)
    rays = np.stack([X0 + V * tt - c[:3, 3] for tt, c in zip(t, cams)])
    cue = pl.track_cue(cams, rays, t, 3, 0.0)
    assert cue.depth == pytest.approx(pl.view_depth(X0, cams[3]), rel=1e-6)
    static = pl.nearest_point(cams[:, :3, 3], np.stack([X0 - c[:3, 3] for c in cams]))[0]
    assert static == pytest.approx(X0, abs=1e-9)  # without times: plain triangulation


def test_a_box_on_a_plane_is_placed_where_it_meets_it():
    """A camera 1 above a floor, looking level (f = 100, cy = 50): the floor at row centre v has depth
    100 / (v - 50). A box whose lowest pixel row is 69 meets the floor at the row's lower edge, v = 70: depth 5."""
    H, W, f, cy = 100, 80, 100.0, 50.0
    v = np.arange(H)[:, None] + 0.5 + np.zeros((1, W))
    depth = np.where(v > cy, f * 1.0 / np.maximum(v - cy, 1e-6), 0.0).astype(np.float32)
    box = np.zeros((H, W), bool)
    box[40:70, 30:50] = True
    depth[box] = 4.0  # what the subject's own pixels hold does not matter
    cue = pl.contact_cue(box, depth)
    assert cue.depth == pytest.approx(5.0, rel=1e-4) and cue.name == "contact"
    floating = np.zeros((H, W), bool)
    floating[40:70, 30:50] = True
    depth2 = np.zeros((H, W), np.float32)  # nothing below it: no contact
    assert pl.contact_cue(floating, depth2) is None


def test_cues_combine_by_their_spreads_and_outliers_are_dropped():
    c = pl.combine([pl.Cue("a", 10.0, 1.0), pl.Cue("b", 12.0, 2.0)])
    assert c.depth == pytest.approx((10 * 1 + 12 * 0.25) / 1.25) and c.name == "a"
    assert c.spread == pytest.approx(1 / np.sqrt(1.25))
    c = pl.combine([pl.Cue("a", 10.0, 1.0), pl.Cue("b", 10.5, 1.0), pl.Cue("c", 30.0, 1.0)])
    assert c.depth == pytest.approx(10.25)


def test_size_constancy_gives_depth_from_apparent_size():
    # a rigid subject at depths 4, 5, 8 has sizes 100 / d; one frame's other cues say nothing (nan)
    depths, sizes = np.array([4.0, 5.0, np.nan, 8.0]), np.array([25.0, 20.0, 12.5, 12.5])
    cues = pl.size_cues(depths, np.array([0.1, 0.1, np.nan, 0.1]), sizes)
    assert cues[2].depth == pytest.approx(8.0) and cues[0].depth == pytest.approx(4.0)
    assert cues[2].spread == pytest.approx(pl.MIN_SPREAD * 8.0)


def test_fill_holes_and_components():
    """A ring's hole is filled (a region touching the border is not); components come largest first, those under
    the area dropped."""
    ring = np.ones((5, 5), bool)
    ring[2, 2] = False
    assert fill_holes(ring).all()
    open_ring = ring.copy()
    open_ring[2, 0] = open_ring[2, 1] = False  # a channel from the hole to the border
    assert not fill_holes(open_ring)[2, 2]
    m = np.zeros((10, 10), bool)
    m[0:3, 0:3] = True  # 9 px
    m[6:10, 5:10] = True  # 20 px
    m[0, 9] = True  # a speck
    parts = components(m, 2)
    assert [int(p.sum()) for p in parts] == [20, 9]


def test_soft_alpha_and_composite():
    m = np.zeros((5, 5), bool)
    m[1:4, 1:4] = True
    a = soft_alpha(m, 1.0)
    assert a[2, 2] == 1.0 and a[1, 2] == pytest.approx(0.75) and a[0, 2] == pytest.approx(0.25) and a[0, 0] < 0.25
    base, rgb = torch.zeros(1, 2, 3), torch.ones(1, 2, 3)
    out = composite(base, torch.tensor([[2.0, 2.0]]), rgb, torch.tensor([[0.5, 1.0]]), torch.tensor([[1.0, 2.5]]),
                    0.1)
    assert out[0, 0].tolist() == [0.5] * 3 and out[0, 1].tolist() == [0.0] * 3  # behind the base by 25%: hidden


SPHERE, RADIUS = np.array([0.2, -0.1, -5.0]), 0.6


def _sphere_view(c2w, intr):
    """The sphere's exact mask [H, W] and view-axis depth [H, W] (0 off it) at a camera."""
    o, d = pixel_rays(c2w, intr)
    oc = o - SPHERE
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - RADIUS ** 2)
    t = -b - np.sqrt(np.maximum(disc, 0))
    hit = (disc > 0) & (t > 0)
    X = o + t[..., None] * d
    z = -((X - c2w[:3, 3]) @ c2w[:3, :3])[..., 2]
    return hit, np.where(hit, z, 0.0)


def test_a_spheres_layer_baked_from_its_cameras_is_reproduced_at_a_new_pose(tmp_path):
    """Cameras on an arc around a sphere, each with its exact silhouette as prepare's subject and a wall's depth
    behind (the fields' error: the subject put on the wall): the baked placement finds the sphere's centre
    depth (the cameras' rays through its centroids meet there), and the layer drawn at a pose between two
    captured ones covers the sphere's true silhouette there (IoU > 0.9) with the sphere's front at the right
    depth."""
    W, H = 96, 64
    intr = Intrinsics(80.0, 80.0, W / 2, H / 2, W, H)
    cams = _ring_of_cameras(SPHERE, n=9, degrees=40.0)
    names = [f"{k:03d}" for k in range(len(cams))]
    for k, c2w in enumerate(cams):
        hit, z = _sphere_view(c2w, intr)
        write_mask(tmp_path / "masks" / f"{names[k]}.png", hit)
        write_mask(tmp_path / SILHOUETTES / f"{names[k]}.png", hit)  # prepare found the sphere as the subject
        rgb = np.zeros((H, W, 3))
        rgb[hit] = [0.9, 0.2, 0.1]
        write_rgb(tmp_path / "images" / f"{names[k]}.png", rgb)
        (tmp_path / "maps").mkdir(exist_ok=True)
        np.savez(tmp_path / "maps" / f"{names[k]}.npz", depth=np.full((H, W), 11.0, np.float16))
    write_json(tmp_path / "sources.json", {"step": 1, "names": names, "times": np.linspace(0, 1, 9).tolist()})
    bake_subject(tmp_path, cams, [intr] * len(cams), SubjectConfig())
    layer = SubjectLayer(tmp_path, torch.from_numpy(cams), [intr] * len(cams), SubjectConfig())
    placed = layer.info["frames"][4]["subjects"][0]
    assert placed["depth"] == pytest.approx(5.0, rel=0.03) and placed["cue"] != "field"
    view = look_at(SPHERE + 5.0 * np.array([np.sin(np.radians(2.5)), 0.1, np.cos(np.radians(2.5))]), SPHERE)
    rgb, alpha, depth = layer.draw(torch.from_numpy(view), intr, 0.5)
    truth, true_z = _sphere_view(view, intr)
    drawn = alpha.numpy() > 0.5
    assert (drawn & truth).sum() / (drawn | truth).sum() > 0.9
    centre = np.unravel_index(np.argmin(np.where(truth, true_z, np.inf)), truth.shape)
    assert depth[centre].item() == pytest.approx(true_z[centre], rel=0.03)
    assert rgb[centre].tolist() == pytest.approx([0.9, 0.2, 0.1], abs=0.01)


@pytest.mark.parametrize("moving", [False, True])
def test_without_the_subject_prepare_found_there_is_no_subject_layer(tmp_path, moving):
    """A clip without a moving subject, or with movers in its motion masks that prepare did not take as the
    subject (no silhouettes): the layer is baked empty and textured renders draw as they did without it."""
    W, H = 32, 24
    intr = Intrinsics(30.0, 30.0, W / 2, H / 2, W, H)
    cams = _ring_of_cameras(SPHERE, n=5)
    names = [f"{k:03d}" for k in range(5)]
    (tmp_path / "maps").mkdir()
    mover = np.zeros((H, W), bool)
    mover[8:16, 10:20] = moving
    for name in names:
        write_mask(tmp_path / "masks" / f"{name}.png", mover)
        np.savez(tmp_path / "maps" / f"{name}.npz", depth=np.full((H, W), 5.0, np.float16))
    write_json(tmp_path / "sources.json", {"step": 1, "names": names, "times": np.linspace(0, 1, 5).tolist()})
    bake_subject(tmp_path, cams, [intr] * 5, SubjectConfig())
    assert SubjectLayer.baked(tmp_path) and not SubjectLayer.present(tmp_path)
