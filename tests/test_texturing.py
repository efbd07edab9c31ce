"""The textured render (image-based rendering on the learned geometry): each function against numbers worked by
hand, then the texturing of views of scenes whose geometry is known exactly (a textured plane, an occluder, a
moving square), built as a run's real source folder and read through `SourceFrames`."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from nsff_core import rendering as vr
from nsff_core import texturing as tx
from nsff_core.cameras import Intrinsics
from nsff_core.config import TextureConfig, preset
from nsff_core.files import write_json
from nsff_core.images import read_rgb, write_mask, write_rgb
from nsff_core.model import NSFFModel
from nsff_core.rays import NDC, camera_rays, world_to_ndc
from nsff_core.scene_data import SceneMeta
from nsff_core.sources import SOURCES, SourceFrames, ViewTexture

# -- the functions, by hand ------------------------------------------------------------------------------------


def test_piece_transmittance():
    T, T_out = vr.piece_transmittance(torch.tensor([0.5]), torch.tensor([[0.2, 0.5]]))
    assert torch.allclose(T, torch.tensor([[0.5, 0.4]])) and torch.allclose(T_out, torch.tensor([0.2]))


def test_surface_depth_is_one_surface_not_the_mean_between_two():
    w = torch.tensor([[0.1, 0.4, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0]])
    s = torch.tensor([[0.1, 0.2, 0.5, 0.6], [0.3, 0.4, 0.5, 0.6]])
    # cumulative 0.1, 0.5, 0.5, 1.0: half (0.5) is reached at sample 1 (s = 0.2); within 0.05 only that sample
    assert torch.allclose(vr.surface_depth(w, s, 0.05), torch.tensor([0.2, 0.3]))  # no weight: the first sample
    # within 0.35 of 0.2: samples 0, 1 (and 2, of no weight), not 3: (0.1 * 0.1 + 0.4 * 0.2) / 0.5
    assert vr.surface_depth(w, s, 0.35)[0] == pytest.approx(0.18)
    assert vr.expected_value(w, s)[0] == pytest.approx(0.39)  # the mean lies between the two surfaces


def test_depth_agreement():
    z = torch.tensor([[4.0, 5.0, 2.5, -1.0, 4.0]])
    seen = torch.tensor([[4.0, 4.0, 2.0, 4.0, 0.0]])
    # NDC disparities 2 / z: 0.5 against 0.5; 0.4 against 0.5 (gap 0.1 of 0.25: 0.6 left); 0.8 against 1.0
    assert torch.allclose(tx.depth_agreement(z, seen, 0.25), torch.tensor([[1.0, 0.6, 0.2, 0.0, 0.0]]))
    assert torch.allclose(tx.depth_agreement(z, seen, 0.25, near=0.5), torch.tensor([[1.0, 0.8, 0.6, 0.0, 0.0]]))


def test_disparity_gap_and_surface_crossings():
    assert torch.allclose(tx.disparity_gap(torch.tensor([4.0, 2.0]), torch.tensor([2.0, 4.0])), torch.tensor([-0.5, 0.5]))
    s = torch.tensor([[0.1, 0.2, 0.3, 0.4]])
    gap = torch.tensor([[[0.3, 0.1, -0.1, -0.3]], [[0.2, 0.1, 0.05, 0.01]], [[0.1, -0.3, 0.2, -0.2]]])  # [K=3, R=1, M=4]
    s_cross, found = tx.surface_crossings(gap, torch.ones_like(gap, dtype=torch.bool), s)
    # source 0 crosses half-way between 0.2 and 0.3; source 1 never; source 2 first between 0.1 and 0.2 (a quarter)
    assert found[:, 0].tolist() == [True, False, True]
    assert s_cross[0, 0].item() == pytest.approx(0.25) and s_cross[2, 0].item() == pytest.approx(0.125)
    valid = torch.ones_like(gap, dtype=torch.bool)
    valid[0, 0, 2] = False  # where source 0 saw nothing, its surface cannot be crossed
    assert not tx.surface_crossings(gap, valid, s)[1][0, 0]


def test_weight_spread_thickness_weight_and_first_then():
    w = torch.tensor([[0.25, 0.0, 0.25], [0.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
    s = torch.tensor([[0.2, 0.3, 0.4], [0.2, 0.3, 0.4], [0.2, 0.3, 0.4]])
    # two equal weights 0.2 apart: 0.1 from their mean; one sample: 0; no weight: 0
    assert torch.allclose(vr.weight_spread(w, s), torch.tensor([0.1, 0.0, 0.0]), atol=1e-6)
    assert torch.allclose(tx.thickness_weight(torch.tensor([0.0, 0.05]), 0.05), torch.tensor([1.0, math.exp(-1)]))
    colour, conf = tx.first_then(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([0.75]), torch.tensor([[0.0, 1.0, 0.0]]),
                                 torch.tensor([0.5]))
    # 0.75 from a, then half of the 0.25 left from b: 0.875, colour (0.75 a + 0.125 b) / 0.875
    assert conf.item() == pytest.approx(0.875) and torch.allclose(colour, torch.tensor([[6 / 7, 1 / 7, 0.0]]))


def test_ulr_weights():
    p = torch.tensor([[0.1], [0.2], [0.4]])
    # k = 2: the third penalty (0.4) is the threshold; w = (1 - p / 0.4) / p
    assert torch.allclose(tx.ulr_weights(p, torch.ones_like(p), 2)[:, 0], torch.tensor([7.5, 2.5, 0.0]))
    # a hidden source ranks last: p = 0.2 + 100, which becomes the threshold
    w = tx.ulr_weights(p, torch.tensor([[1.0], [0.0], [1.0]]), 2)[:, 0]
    assert torch.allclose(w, torch.tensor([(1 - 0.1 / 100.2) / 0.1, 0.0, (1 - 0.4 / 100.2) / 0.4]))
    # as many sources as k: no threshold, 1 / p
    assert torch.allclose(tx.ulr_weights(p, torch.ones_like(p), 3)[:, 0], torch.tensor([10.0, 5.0, 2.5]))


def test_blend_sources_and_recolour_layer():
    colours = torch.tensor([[[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]])
    colour, conf = tx.blend_sources(colours, torch.tensor([[3.0], [1.0]]), torch.tensor([[1.0], [0.5]]))
    assert torch.allclose(colour, torch.tensor([[3 / 3.5, 0.5 / 3.5, 0.0]])) and conf.item() == pytest.approx(3.5 / 4)
    _, none = tx.blend_sources(colours, torch.zeros(2, 1), torch.ones(2, 1))
    assert none.item() == 0.0
    out = tx.recolour_layer(torch.tensor([[0.2, 0.2, 0.2]]), torch.tensor([0.5]), torch.tensor([[1.0, 0.0, 0.0]]),
                            torch.tensor([0.5]))
    assert torch.allclose(out, torch.tensor([[0.35, 0.1, 0.1]]))


def test_sample_maps_inside_weight_angles_and_resolution():
    maps = torch.tensor([[[[0.0, 1.0], [2.0, 3.0]]]])  # [1, 1, 2, 2]
    uv = torch.tensor([[[0.5, 0.5], [1.0, 1.0], [1.4, 0.6], [1.5, 1.5]]])
    assert torch.allclose(tx.sample_maps(maps, uv, 2, 2)[0, :, 0], torch.tensor([0.0, 1.5, 0.9 + 0.2, 3.0]))
    assert torch.allclose(tx.sample_maps(maps, uv[:, 2:3], 2, 2, "nearest")[0, :, 0], torch.tensor([1.0]))
    assert torch.allclose(tx.inside_weight(torch.tensor([[[0.5, 5.0], [5.0, 5.0], [-1.0, 5.0]]]), 10, 10),
                          torch.tensor([[0.25, 1.0, 0.0]]))
    X = torch.tensor([[[0.0, 0.0, -1.0]]]).expand(2, 1, 3)
    eye, centres = torch.zeros(3), torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert torch.allclose(tx.ray_angles(X, eye, centres)[:, 0], torch.tensor([math.pi / 4, 0.0]), atol=1e-6)
    assert torch.allclose(tx.resolution_penalty(X, eye, centres)[:, 0], torch.tensor([math.sqrt(2) - 1, 1.0]))
    # one point for all the sources, [1, R, 3], broadcast: the same figures
    assert torch.allclose(tx.ray_angles(X[:1], eye, centres)[:, 0], torch.tensor([math.pi / 4, 0.0]), atol=1e-6)
    assert tx.resolution_penalty(X[:1], eye, centres).shape == (2, 1)
    assert torch.allclose(tx.resolution_penalty(X[:1], eye, centres)[:, 0], torch.tensor([math.sqrt(2) - 1, 1.0]))
    assert tx.sharpness(torch.tensor(1.0), 1.0).item() == pytest.approx(0.5)


# -- views of scenes with known geometry ------------------------------------------------------------------------

W, H, F = 64, 48, 60.0
INTR = Intrinsics(F, F, W / 2, H / 2, W, H)
PLANE_Z = -5.0


def plane_colour(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([0.5 + 0.4 * np.sin(3 * x), 0.5 + 0.4 * np.cos(2 * y), 0.5 + 0.3 * np.sin(x + y)], -1)


def camera(x: float) -> np.ndarray:
    c2w = np.eye(4)
    c2w[0, 3] = x
    return c2w


def pixel_rays(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World origin [3] and directions [H, W, 3] (camera-z component -1) of every pixel centre."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - INTR.cx) / F, -(v - INTR.cy) / F, -np.ones_like(u)], -1) @ c2w[:3, :3].T
    return c2w[:3, 3], d


def hit(c2w: np.ndarray, z: float) -> np.ndarray:
    """Where each pixel's ray meets the plane Z = z: [H, W, 3]."""
    o, d = pixel_rays(c2w)
    return o + (z - o[2]) / d[..., 2:3] * d


def make_run(tmp_path, cams: list[np.ndarray], images: list[np.ndarray], depths: list[np.ndarray],
             masks: list[np.ndarray], cfg: TextureConfig | None = None) -> tuple[NSFFModel, SourceFrames]:
    """A model of these cameras (identity normalisation; its fields untrained: the geometry comes from the test)
    and a run folder whose sources are the given images, depth maps and motion masks."""
    n = len(cams)
    meta = SceneMeta([INTR] * n, np.stack(cams), np.linspace(0, 1, n), {"average_pose": np.eye(4).tolist(),
                     "scale": 1.0}, NDC(2 * F / W, 2 * F / H, 1.0), [f"{k:05d}" for k in range(n)])
    model = NSFFModel(preset("nsff-cpu").model, meta).eval()
    src = tmp_path / SOURCES
    for k, name in enumerate(meta.names):
        write_rgb(src / "images" / f"{name}.png", images[k])
        write_mask(src / "masks" / f"{name}.png", masks[k])
        (src / "maps").mkdir(parents=True, exist_ok=True)
        np.savez(src / "maps" / f"{name}.npz", depth=depths[k].astype(np.float16))
    write_json(src / "sources.json", {"step": 0, "names": meta.names, "times": meta.times.tolist(), "size": [W, H],
                                      "full_size": None, "typical_depth": 5.0})
    return model, SourceFrames(tmp_path, model, cfg or TextureConfig())


def plane_run(tmp_path, xs=(0.0, 0.4), **kw):
    cams = [camera(x) for x in xs]
    images = [plane_colour(*hit(c, PLANE_Z)[..., :2].transpose(2, 0, 1)) for c in cams]
    return make_run(tmp_path, cams, images, [np.full((H, W), 5.0)] * len(cams), [np.zeros((H, W), bool)] * len(cams),
                    **kw)


def t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32)


def interior(a: np.ndarray, margin: int = 3) -> np.ndarray:
    return a[margin:-margin, margin:-margin]


def test_a_textured_plane_is_reproduced_exactly_at_a_source_pose(tmp_path):
    model, src = plane_run(tmp_path)
    for k in range(2):
        view = ViewTexture(src, model.c2w[k], H, k)
        colour, conf = view.colour_static(t(hit(camera((0.0, 0.4)[k]), PLANE_Z).reshape(-1, 3)))
        truth = read_rgb(tmp_path / SOURCES / "images" / f"{k:05d}.png") / 255.0
        assert np.abs(interior(colour.reshape(H, W, 3).numpy() - truth)).max() < 1e-4, k
        assert interior(conf.reshape(H, W).numpy()).min() > 0.999


def test_the_layers_of_a_render_are_recoloured_at_their_surface(tmp_path):
    """`shade` on a plain render's layers: the static layer (opacity 0.8, at the plane) takes the source's colour
    in its share, the rest of the pixel keeps the field's colour."""
    model, src = plane_run(tmp_path)
    uv = torch.from_numpy(np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1).reshape(-1, 2)).float()
    rays = model.ndc_rays(model.c2w[0], uv, F, F, W / 2, H / 2)
    s_plane = (1 + 2 / PLANE_Z - rays.origins[:, 2]) / rays.directions[:, 2]  # z_ndc = 1 + 2 n / Z
    R = uv.shape[0]
    field = torch.tensor([0.1, 0.2, 0.3])
    out = {"rgb": torch.ones(R, 3), "static_rgb": 0.8 * field.expand(R, 3), "static_opacity": torch.full((R,), 0.8),
           "static_s": s_plane, "dynamic_rgb": 0.2 * field.expand(R, 3), "dynamic_opacity": torch.full((R,), 0.2),
           "dynamic_s": torch.full((R,), 0.05), "dynamic_spread": torch.zeros(R)}  # in the air near the camera:
    # no source sees it
    rgb = ViewTexture(src, model.c2w[0], H, 0).shade(rays, out).reshape(H, W, 3).numpy()
    truth = read_rgb(tmp_path / SOURCES / "images" / "00000.png") / 255.0
    assert np.abs(interior(rgb - (0.8 * truth + 0.2 * field.numpy()))).max() < 1e-4


def test_an_occluder_makes_the_visibility_test_reject_a_source(tmp_path):
    """Source 0 saw a red occluder at depth 3 over part of the plane: where the view's plane points lie behind
    it, source 0 cannot see them and their colour is source 1's, never red."""
    cams = [camera(0.0), camera(0.4)]
    images = [plane_colour(*hit(c, PLANE_Z)[..., :2].transpose(2, 0, 1)) for c in cams]
    depths = [np.full((H, W), 5.0), np.full((H, W), 5.0)]
    block = (slice(10, 30), slice(20, 44))
    images[0][block] = (1.0, 0.0, 0.0)
    depths[0][block] = 3.0
    model, src = make_run(tmp_path, cams, images, depths, [np.zeros((H, W), bool)] * 2)
    target = camera(0.1)
    X = t(hit(target, PLANE_Z).reshape(-1, 3))
    colour, conf = ViewTexture(src, t(target), H, 0).colour_static(X)
    # which of the view's points fall on the occluder in source 0's image
    uv0, _ = tx.project_into(X[None], model.c2w[:1], torch.tensor([[F, F, W / 2, H / 2]]))
    behind = ((uv0[0, :, 1] > 11) & (uv0[0, :, 1] < 29) & (uv0[0, :, 0] > 21) & (uv0[0, :, 0] < 43)).numpy()
    assert behind.sum() > 100
    # the expected colour: source 1's image read bilinearly where the points project (OpenCV, not the code)
    uv1, _ = tx.project_into(X[None], model.c2w[1:], torch.tensor([[F, F, W / 2, H / 2]]))
    img1 = (read_rgb(tmp_path / SOURCES / "images" / "00001.png") / 255.0).astype(np.float32)
    m = (uv1[0].numpy() - 0.5).reshape(H, W, 2).astype(np.float32)
    ref = cv2.remap(img1, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)
    c = colour.numpy()
    assert np.abs(c[behind] - ref[behind]).max() < 1e-4 and conf.numpy()[behind].min() > 0.999
    assert c[behind][:, 0].max() < 0.95  # nothing of the red occluder (the plane's red channel stays below 0.9)


def test_a_pixel_no_source_sees_keeps_the_field_colour(tmp_path):
    model, src = plane_run(tmp_path)
    X = torch.tensor([[40.0, 0.0, -5.0], [0.0, 0.0, 5.0]])  # far off every image, and behind every camera
    tex, conf = ViewTexture(src, model.c2w[0], H, 0).colour_static(X)
    assert torch.equal(conf, torch.zeros(2))
    field = torch.tensor([[0.3, 0.6, 0.9], [0.1, 0.1, 0.1]])
    assert torch.equal(tx.recolour_layer(field, torch.ones(2), tex, conf), field)


def test_a_moving_square_at_time_n_is_textured_from_frame_n_only(tmp_path):
    """A square 1 unit in front of a grey plane moves right frame by frame, red, then green, then blue. At frame 1's
    time its points take frame 1's green, and the plane behind where it is then takes the plane's grey from the
    frames where it is elsewhere, never green from inside frame 1's motion mask."""
    cams = [camera(x) for x in (-0.3, 0.0, 0.3)]
    colours = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]
    images, depths, masks = [], [], []
    for k, c in enumerate(cams):
        on = hit(c, -4.0)
        square = (np.abs(on[..., 0] - (-0.8 + 0.8 * k)) < 0.25) & (np.abs(on[..., 1]) < 0.25)
        img = np.full((H, W, 3), 0.5)
        img[square] = colours[k]
        images.append(img)
        depths.append(np.where(square, 4.0, 5.0))
        masks.append(square)
    model, src = make_run(tmp_path, cams, images, depths, masks)
    target = camera(0.1)
    view = ViewTexture(src, t(target), H, 1)
    assert view.dynamic[1].frames == [1]
    on = hit(target, -4.0).reshape(-1, 3)
    inner = (np.abs(on[:, 0]) < 0.15) & (np.abs(on[:, 1]) < 0.15)  # the square's points at frame 1's time
    ndc = world_to_ndc(t(on[inner]), model.meta.ndc)
    colour, conf = view.colour_dynamic(1, ndc, torch.zeros(int(inner.sum()), 3))
    assert torch.allclose(colour, torch.tensor([0.0, 1.0, 0.0]).expand_as(colour), atol=1e-2)
    assert conf.min() > 0.999
    behind = t(hit(target, PLANE_Z).reshape(-1, 3)[inner])
    grey, conf_s = view.colour_static(behind)
    assert conf_s.min() > 0.5 and torch.allclose(grey, torch.full_like(grey, 0.5), atol=1e-2)
    cfg = TextureConfig(dynamic_neighbours=True)
    assert ViewTexture(SourceFrames(tmp_path, model, cfg), t(target), H, 1).dynamic[1].frames == [1, 0, 2]


@pytest.mark.parametrize("edge", ["image border", "motion mask"])
def test_the_blend_is_continuous_where_a_source_stops_seeing(tmp_path, edge):
    """Points walking off the only source's view (its image border, or into its motion mask): the pixel passes
    from the texture to the field's colour without a jump."""
    mask = np.zeros((H, W), bool)
    if edge == "motion mask":
        mask[:, 40:] = True
    cams = [camera(0.0)]
    img = plane_colour(*hit(cams[0], PLANE_Z)[..., :2].transpose(2, 0, 1))
    model, src = make_run(tmp_path, cams, [img], [np.full((H, W), 5.0)], [mask])
    stop = W + 4.0 if edge == "image border" else 50.0
    u = torch.linspace(30.0, stop, 4000)
    o, d = camera_rays(model.c2w[0], F, F, W / 2, H / 2, torch.stack([u, torch.full_like(u, 24.5)], -1))
    X = o + 5.0 * d  # d has camera-z component -1: on the plane 5 in front
    tex, conf = ViewTexture(src, model.c2w[0], H, 0).colour_static(X)
    field = torch.tensor([0.9, 0.1, 0.9]).expand_as(tex)
    out = tx.recolour_layer(field, torch.ones(len(u)), tex, conf)
    assert conf[0] > 0.999 and conf[-1] == 0.0 and torch.equal(out[-1], field[-1])
    step = (out[1:] - out[:-1]).abs().max().item()
    assert step < 0.01, step  # 4000 points over 20-38 px: a ramp, not a seam


@pytest.mark.parametrize("moving", [False, True])
def test_a_ghost_of_the_dynamic_layer_takes_the_background_unless_frame_n_sees_motion(tmp_path, moving):
    """The dynamic layer floats 0.05 NDC in front of the plane every source sees, where frame 0 sees nothing of it:
    the sources' surface crosses the ray there, so its colour is the plane's, unless frame 0's motion mask says a
    mover is at that place at its time."""
    cams = [camera(0.0), camera(0.4)]
    images = [plane_colour(*hit(c, PLANE_Z)[..., :2].transpose(2, 0, 1)) for c in cams]
    masks = [np.zeros((H, W), bool), np.zeros((H, W), bool)]
    masks[0][:, :] = moving
    model, src = make_run(tmp_path, cams, images, [np.full((H, W), 5.0)] * 2, masks)
    target = camera(0.2)
    uv = torch.tensor([[20.5, 20.5], [40.5, 30.5]])
    rays = model.ndc_rays(t(target), uv, F, F, W / 2, H / 2)
    s_plane = (1 + 2 / PLANE_Z - rays.origins[:, 2]) / rays.directions[:, 2]
    view = ViewTexture(src, t(target), H, 0)
    tex, conf = view.colour_background(rays, s_plane - 0.05, 0)
    if moving:
        assert torch.equal(conf, torch.zeros(2))
        return
    X = t(hit(target, PLANE_Z).reshape(H, W, 3)[[20, 30], [20, 40]])
    plane, _ = view.colour_static(X)
    band = src.cfg.background_band
    assert torch.allclose(conf, torch.full((2,), 1 - 0.05 / band), atol=1e-3)  # the crossing lies 0.05 from s
    assert torch.allclose(tex, plane, atol=1e-3)
