"""The frozen moment's baking (nsff_core.moment) against hand-made depth maps and cameras with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from nsff_core.cameras import Intrinsics, look_at, project
from nsff_core.files import write_json
from nsff_core.images import write_mask, write_rgb
from nsff_core.moment import (DYNAMIC, POINT_PX, STATIC, SUBJECT_TOLERANCE, covered, decode_blocks, depth_edges,
                              encode_block, fill_holes, lift, seen_as_subject, smooth_depth, thin_to_voxels,
                              write_moment)
from nsff_core.subject.layer import SILHOUETTES, SUBJECT

INTR = Intrinsics(fx=40.0, fy=40.0, cx=16.0, cy=12.0, width=32, height=24)


def test_lift_is_projection_inverted():
    """A pixel lifted by its depth projects back onto that pixel at that depth (cameras.project, OpenCV's own
    convention, computed apart from `lift`'s OpenGL one)."""
    c2w = look_at(np.array([0.3, -0.2, 2.0]), np.array([0.0, 0.1, 0.0]))
    depth = np.random.default_rng(0).uniform(1.0, 3.0, (INTR.height, INTR.width))
    pts = lift(depth, c2w, INTR)
    uv, z = project(pts.reshape(-1, 3), c2w, INTR.matrix())
    v, u = np.mgrid[:INTR.height, :INTR.width]
    assert np.allclose(uv, np.stack([u + 0.5, v + 0.5], -1).reshape(-1, 2), atol=1e-9)
    assert np.allclose(z, depth.reshape(-1), atol=1e-9)


def test_lift_by_hand():
    """The identity camera looks down -z: pixel (col 26, row 2), centre (26.5, 2.5), at depth 2 is at
    x = (26.5 - 16) / 40 * 2 = 0.525, y = -(2.5 - 12) / 40 * 2 = 0.475, z = -2."""
    depth = np.full((INTR.height, INTR.width), 2.0)
    assert np.allclose(lift(depth, np.eye(4), INTR)[2, 26], [0.525, 0.475, -2.0])


def test_depth_edges_mark_both_sides_of_a_step_only():
    d = np.ones((4, 6))
    d[:, 3:] = 1.2  # a 20% step between columns 2 and 3
    d[0, 0] = 1.02  # 2%: under the 5% tolerance
    edge = depth_edges(d, 0.05)
    expected = np.zeros((4, 6), bool)
    expected[:, 2:4] = True
    assert (edge == expected).all()


def test_smooth_depth_drops_a_lone_flyer_and_keeps_a_slope():
    d = np.tile(np.linspace(1.0, 1.3, 20, dtype=np.float32), (12, 1))  # a slope: 1.6% a pixel, no edge
    d[6, 10] = 3.0  # a flying pixel
    med, ok = smooth_depth(d)
    assert not ok[6, 10] and med[6, 10] == pytest.approx(1.0 + 0.3 * 10 / 19, rel=1e-6)  # the slope's own
    assert ok[2:-2, 2:-2].sum() == (8 * 16) - 1


def test_thin_to_voxels_keeps_the_first_point_of_each_voxel():
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [1.2, 0.1, 0.1], [0.9, 0.9, 0.9], [-0.1, 0, 0]])
    assert thin_to_voxels(pts, 1.0).tolist() == [0, 2, 4]


def test_blocks_round_trip_within_half_a_quantisation_step():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(1000, 3)) * [3, 1, 0.2], rng.uniform(-1, 1, (7, 3))
    ca, cb = rng.integers(0, 256, (1000, 3), dtype=np.uint8), rng.integers(0, 256, (7, 3), dtype=np.uint8)
    data = encode_block(STATIC, a, ca) + encode_block(DYNAMIC, b, cb, 0.25)
    assert len(data) % 4 == 0
    got = decode_blocks(data)
    assert [g["layer"] for g in got] == [STATIC, DYNAMIC] and got[1]["time"] == 0.25
    for g, pts, col in zip(got, (a, b), (ca, cb)):
        step = (pts.max(0) - pts.min(0)) / 65535
        assert (np.abs(g["points"] - pts) <= step / 2 + 1e-6 * np.abs(pts).max()).all()
        assert (g["colours"] == col).all()
    assert decode_blocks(encode_block(DYNAMIC, np.zeros((0, 3)), np.zeros((0, 3), np.uint8)))[0]["points"].shape == (0, 3)


def _sources(folder, cams, depths, masks, colours):
    """A run's sources folder as sources.write_sources leaves it, made by hand."""
    names = [f"f{j}" for j in range(len(cams))]
    for j, name in enumerate(names):
        (folder / "maps").mkdir(parents=True, exist_ok=True)
        np.savez(folder / "maps" / f"{name}.npz", depth=depths[j].astype(np.float16))
        write_rgb(folder / "images" / f"{name}.png",
                  np.ascontiguousarray(np.broadcast_to(np.array(colours[j], np.uint8), (INTR.height, INTR.width, 3))))
        write_mask(folder / "masks" / f"{name}.png", masks[j])
    write_json(folder / "sources.json", {"step": 7, "names": names, "times": [j / (len(cams) - 1) for j in
                                                                               range(len(cams))],
                                         "typical_depth": 2.0})
    return names


def test_write_moment_lifts_static_and_moving_pixels(tmp_path):
    """Two cameras facing a wall at z = -2 (normalised; world = normalised / scale) with a square of moving
    pixels in frame 1: the static layer lies on the wall (in world units), never from inside the moving square,
    and is thinned where both frames see the same spot; the dynamic layer at frame 1 is the square's pixels."""
    scale = 0.5
    cams = [look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, -1.0])) for x in (0.0, 0.05)]
    world = [c.copy() for c in cams]
    for w in world:
        w[:3, 3] /= scale
    depths = [np.full((INTR.height, INTR.width), 2.0)] * 2
    moving = np.zeros((INTR.height, INTR.width), bool)
    moving[8:16, 12:20] = True
    _sources(tmp_path, cams, depths, [np.zeros_like(moving), moving], [(200, 10, 10), (10, 200, 10)])
    out = write_moment(tmp_path, np.array(world), scale, [INTR, INTR], mask_dilate_px=0)
    index = __import__("json").loads((out / "moment.json").read_text())
    assert index["step"] == 7 and [f["time"] for f in index["frames"]] == [0.0, 1.0]
    static = decode_blocks((out / "static.bin").read_bytes())[0]
    # on the wall: z = -2 / scale in world units, within the block's quantisation and float16 depth
    assert np.allclose(static["points"][:, 2], -4.0, atol=4e-3)
    # frame 1 sees the wall shifted by exactly one pixel (0.05 / scale = 0.1 world units = 4 / 40, a pixel's
    # footprint): its points coincide with frame 0's and are thinned away (no two kept points closer than the
    # pixel spacing), voxels of 1.5 px (0.15 world units) merge neighbours, and every pixel of frame 0 is within a
    # voxel's diagonal of a kept point
    voxel = 1.5 * 2.0 / scale / INTR.fx
    pts = static["points"]
    gaps = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1)) + np.eye(len(pts)) * 1e9
    assert gaps.min() > 0.09 and len(pts) == index["static"]["points"] < INTR.width * INTR.height
    wall = lift(np.full((INTR.height, INTR.width), 2.0 / scale), world[0], INTR).reshape(-1, 3)
    assert np.sqrt(((wall[:, None] - pts[None]) ** 2).sum(-1)).min(1).max() <= np.sqrt(3) * voxel
    dyn = decode_blocks((out / "dynamic" / "f1.bin").read_bytes())[0]
    assert dyn["layer"] == DYNAMIC and dyn["time"] == 1.0 and len(dyn["points"]) == index["frames"][1]["points"] == 64
    assert (dyn["colours"] == [10, 200, 10]).all()
    uv, _ = project(dyn["points"].astype(np.float64), world[1], INTR.matrix())
    assert uv[:, 0].min() > 12 and uv[:, 0].max() < 20 and uv[:, 1].min() > 8 and uv[:, 1].max() < 16
    # no static point from frame 1's moving square: its green points never fall inside the square
    green = (static["colours"] == [10, 200, 10]).all(1)
    assert green.any() and not inside_square(static["points"][green], world[1], moving).any()
    assert decode_blocks((out / "dynamic" / "f0.bin").read_bytes())[0]["points"].shape == (0, 3)


def inside_square(points, c2w, mask):
    uv, _ = project(points.astype(np.float64), c2w, INTR.matrix())
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < INTR.width) & (v >= 0) & (v < INTR.height)
    out = np.zeros(len(points), bool)
    out[ok] = mask[v[ok], u[ok]]
    return out


def test_moments_between_frames_are_the_nearer_frames_points_carried_by_the_flow(tmp_path):
    """With a scene flow (here a hand-made one: every point moves +x by one world unit a frame), BETWEEN moments
    are baked between two frames at evenly spaced times, each from the nearer frame: frame 1's moving square
    carried back a quarter of the way for the moment 3/4 of the way from frame 0; frame 0 has nothing moving."""
    from nsff_core.moment import BETWEEN

    cams = [look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, -1.0])) for x in (0.0, 0.05)]
    depths = [np.full((INTR.height, INTR.width), 2.0)] * 2
    moving = np.zeros((INTR.height, INTR.width), bool)
    moving[8:16, 12:20] = True
    _sources(tmp_path, cams, depths, [np.zeros_like(moving), moving], [(200, 10, 10), (10, 200, 10)])
    calls = []

    def carry(points, n, direction, alpha):
        calls.append((n, direction, alpha))
        return points + [direction * alpha, 0.0, 0.0]

    out = write_moment(tmp_path, np.array(cams), 1.0, [INTR, INTR], mask_dilate_px=0, carry=carry)
    index = __import__("json").loads((out / "moment.json").read_text())
    assert BETWEEN == 3 and [f["time"] for f in index["frames"]] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert [f["points"] for f in index["frames"]] == [0, 0, 0, 64, 64]
    assert calls == [(1, -1, 0.25)]  # frame 0's empty layer is not carried
    at_1 = decode_blocks((out / index["frames"][4]["file"]).read_bytes())[0]
    between = decode_blocks((out / index["frames"][3]["file"]).read_bytes())[0]
    assert between["time"] == 0.75 and (between["colours"] == at_1["colours"]).all()
    step = (at_1["points"].max(0) - at_1["points"].min(0)) / 65535
    assert np.allclose(between["points"], at_1["points"] - [0.25, 0, 0], atol=2 * step.max() + 1e-6)


def test_seen_as_subject_by_hand():
    """The identity camera's subject: pixels rows 8-15, cols 12-19 at depth 2. The point through pixel (14, 10)'s
    centre is seen as the subject at depth 2, 2.3 (inside the 20% tolerance) and 1 (in front of it); kept at 2.5 and
    3 (a wall behind it), beside the square, and behind the camera."""
    depth = np.full((INTR.height, INTR.width), np.inf)
    depth[8:16, 12:20] = 2.0
    ray = lift(np.ones((INTR.height, INTR.width)), np.eye(4), INTR)[10, 14]  # the pixel's ray at depth 1
    beside = lift(np.ones((INTR.height, INTR.width)), np.eye(4), INTR)[10, 22]
    points = np.array([2.0 * ray, 2.3 * ray, 1.0 * ray, 2.5 * ray, 3.0 * ray, 2.0 * beside, -2.0 * ray])
    assert SUBJECT_TOLERANCE == 0.2
    assert seen_as_subject(points, np.eye(4)[None], [INTR], [depth]).tolist() == [True, True, True, False, False,
                                                                                  False, False]


def test_write_moment_drops_static_points_another_frame_saw_as_subject(tmp_path):
    """Two cameras facing a wall at depth 4 with a subject square at depth 2 in front of it: frame 0's mask missed
    the subject (its pixels would enter the static layer), frame 1's subject layer has it at its placed depth. No
    static point is left on the subject; the wall around it is all kept (the same count as without the subject)."""
    cams = [look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, -1.0])) for x in (0.0, 0.05)]
    square = np.zeros((INTR.height, INTR.width), bool)
    square[8:18, 10:22] = True
    depths = [np.where(square, 2.0, 4.0)] * 2
    _sources(tmp_path, cams, depths, [np.zeros_like(square), square], [(200, 10, 10), (10, 200, 10)])
    (tmp_path / SUBJECT).mkdir()
    (tmp_path / SILHOUETTES).mkdir()  # prepare found the subject (the layer's silhouettes are its)
    np.savez(tmp_path / SUBJECT / "f1.npz", alpha=square.astype(np.float16),
             depth=np.where(square, 2.0, np.inf).astype(np.float16), label=square.astype(np.uint8))
    out = write_moment(tmp_path, np.array(cams), 1.0, [INTR, INTR], mask_dilate_px=0)
    static = decode_blocks((out / "static.bin").read_bytes())[0]["points"]
    assert (np.abs(static[:, 2] + 2.0) < 0.2).sum() == 0  # nothing left at the subject's depth
    wall = np.abs(static[:, 2] + 4.0) < 0.2
    assert wall.sum() > 0.5 * INTR.width * INTR.height * 0.5  # the wall kept (half the frame at least, thinned)
    # a subject from the motion masks alone (no silhouettes from prepare), or none: frame 0's square enters the
    # static layer; the wall is the same
    (tmp_path / SILHOUETTES).rmdir()
    static_before = decode_blocks((write_moment(tmp_path, np.array(cams), 1.0, [INTR, INTR], mask_dilate_px=0)
                                   / "static.bin").read_bytes())[0]["points"]
    assert (np.abs(static_before[:, 2] + 2.0) < 0.2).sum() > 10
    assert (np.abs(static_before[:, 2] + 4.0) < 0.2).sum() == wall.sum()
    # and frame 1's moving layer is its motion-mask pixels again (a layer baked without silhouettes has no subject)
    np.savez(tmp_path / SUBJECT / "f1.npz", alpha=np.zeros_like(square, np.float16),
             depth=np.full(square.shape, np.inf, np.float16), label=np.zeros_like(square, np.uint8))
    out = write_moment(tmp_path, np.array(cams), 1.0, [INTR, INTR], mask_dilate_px=0)
    assert len(decode_blocks((out / "dynamic" / "f1.bin").read_bytes())[0]["points"]) > 0.5 * square.sum()


def test_covered_draws_each_point_px_wide():
    """The point through pixel (col 5, row 7) at depth 2 covers that pixel and the next one right and down (a 2 px
    point); a point behind the camera covers nothing."""
    at = lift(np.full((INTR.height, INTR.width), 2.0), np.eye(4), INTR)[7, 5]
    got = covered(np.array([at, -at]), np.eye(4), INTR)
    assert POINT_PX == 2 and sorted(zip(*np.nonzero(got))) == [(7, 5), (7, 6), (8, 5), (8, 6)]


def test_fill_holes_adds_a_frames_own_pixels_where_nothing_covers_them():
    """A wall at depth 2 whose left half (columns 0-15) is in the layer covers columns 0-16 from the camera (2 px
    points): the frame adds its own pixels of columns 17-31 (15 x 24), and a second frame at the same camera, then
    covered, adds none."""
    wall = lift(np.full((INTR.height, INTR.width), 2.0), np.eye(4), INTR)
    rgb = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    usable = np.ones((INTR.height, INTR.width), bool)
    start = wall[:, :16].reshape(-1, 3)
    depth = np.full((INTR.height, INTR.width), 2.0)
    pts, cols = fill_holes(start, np.zeros((len(start), 3), np.uint8), np.stack([np.eye(4)] * 2), [INTR, INTR],
                           [(usable, depth, rgb), (usable, depth, rgb)])
    assert len(pts) == len(cols) == len(start) + 15 * 24
    assert np.allclose(pts[len(start):], wall[:, 17:].reshape(-1, 3))
    assert covered(pts, np.eye(4), INTR).all()


def test_the_subjects_depth_grown_by_a_pixel_takes_its_neighbours():
    """Grown by 1 px (a 3x3 disc: the four neighbours), a one-pixel subject at depth 2 spreads to its four
    neighbours, not the diagonals; where two subjects' growth meets, the nearer (smaller) depth wins; the subject's
    own pixels keep theirs."""
    from nsff_core.moment import _grown_depth

    d = np.full((9, 9), np.inf, np.float32)
    d[4, 4] = 2.0
    d[4, 6] = 3.0
    g = _grown_depth(d, 1)
    assert g[3, 4] == g[5, 4] == g[4, 3] == 2.0 and g[4, 5] == 2.0  # (4, 5) neighbours both: the nearer
    assert np.isinf(g[3, 3]) and g[4, 7] == 3.0 and g[3, 6] == 3.0
    assert _grown_depth(d, 0) is d
    d[2, 2], d[2, 3] = 2.0, 2.5  # a subject's own pixel keeps its depth beside a nearer one of it
    g = _grown_depth(d, 1)
    assert g[2, 3] == 2.5 and g[2, 4] == 2.5 and g[1, 3] == 2.5 and g[2, 1] == 2.0
