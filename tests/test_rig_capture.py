"""Captures from several cameras (per-frame intrinsics) through prepare -> train -> eval, on real photos."""
import numpy as np

from nsff_core.cameras import Intrinsics, pixel_grid
from nsff_core.files import read_json, write_json
from nsff_core.images import read_mask, read_rgb
from nsff_core.prepare.flow import FlowEstimator
from nsff_core.prepare.masks import epipolar_distance, fundamental_from_poses
from nsff_core.prepare.options import PrepareOptions
from nsff_core.prepare.pipeline import prepare
from tests.conftest import shared_data
from tests.rig_capture import fern_rig, zoom


def test_flow_between_two_cameras_of_one_view_is_their_zoom():
    """One photo through two cameras (a 0.65 crop, shifted): the true flow is the affine map between them."""
    img = read_rgb(sorted(shared_data("fern_llff/images_8").iterdir())[0])
    a, A = zoom(img, 1.0, 0.0, 0.0, 168, 126)
    b, B = zoom(img, 0.65, -0.1, 0.08, 168, 126)
    M = B @ np.linalg.inv(A)  # pixels of a -> the same rays in b
    x = pixel_grid(168, 126)
    true = x @ M[:2, :2].T + M[:2, 2] - x
    K_a = A @ np.diag([400.0, 400.0, 1.0])  # any camera of the photo: only K_b K_a^-1 = M matters
    K_b = B @ np.diag([400.0, 400.0, 1.0])
    est = FlowEstimator()
    with_cameras = est.pair(a, b, K_a, K_b)
    plain = est.pair(a, b)
    err = lambda f, v: float(np.median(np.linalg.norm(f - true, axis=-1)[v]))  # noqa: E731
    print("zoom flow median error: with cameras", err(with_cameras.fwd, with_cameras.fwd_valid),
          "plain", err(plain.fwd, plain.fwd_valid), "valid", with_cameras.fwd_valid.mean(), plain.fwd_valid.mean())
    assert with_cameras.fwd_valid.mean() > 0.3  # the zoomed view sees 0.65^2 of the wide one
    assert err(with_cameras.fwd, with_cameras.fwd_valid) < 0.5
    # backwards too: b's every pixel lies inside a
    true_b = x @ np.linalg.inv(M)[:2, :2].T + np.linalg.inv(M)[:2, 2] - x
    assert with_cameras.bwd_valid.mean() > 0.9
    assert float(np.median(np.linalg.norm(with_cameras.bwd - true_b, axis=-1))) < 0.5


def test_rig_capture_prepares_trains_and_evaluates_with_each_frames_camera(tmp_path):
    cap = fern_rig(shared_data("fern_llff"), tmp_path / "rig")
    report = prepare(cap, tmp_path / "scene", PrepareOptions())
    tf = read_json(tmp_path / "scene" / "transforms.json")
    given = read_json(cap / "transforms.json")["frames"]
    assert "fl_x" not in tf  # no camera shared by all frames
    for f, g in zip(tf["frames"], given):
        assert Intrinsics.from_json(f) == Intrinsics.from_json(g)

    # flows between frames of different cameras follow the static scene's epipolar geometry
    scene = tmp_path / "scene"
    for k in (1, 4, 8):  # camera pairs (1, 2), (1, 2), (2, 0)
        a, b = tf["frames"][k], tf["frames"][k + 1]
        fl = np.load(scene / a["flow_path"])
        F = fundamental_from_poses(np.array(a["transform_matrix"]), np.array(b["transform_matrix"]),
                                   Intrinsics.from_json(a).matrix(), Intrinsics.from_json(b).matrix())
        d = epipolar_distance(fl["flow_fwd"].astype(np.float64), F)[fl["fwd_valid"]]
        print(f"frame {k}: epipolar median {np.median(d):.2f} px, consistent {fl['fwd_valid'].mean():.2f}")
        assert np.median(d) < 1.0 and fl["fwd_valid"].mean() > 0.3
    # a static scene (a plant indoors: some leaves and reflections do change between the photos)
    masked = np.mean([read_mask(scene / f["mask_path"]).mean() for f in tf["frames"]])
    print("rig masks:", masked, report["motion_masks"])
    assert masked < 0.35
    assert report["depth_prior"]["sparse_points_per_frame"] > 100

    from nsff_core.config import apply_overrides, preset  # torch from here on
    from nsff_core.evaluation import evaluate
    from nsff_core.novel_views import load_trained_model
    from nsff_core.trainer import Trainer
    cfg = apply_overrides(preset("rfct-fast"), ["train.steps=300", "train.preview_every=1000000"])
    result = Trainer(scene, tmp_path / "run", cfg).train(finish=False)  # its own scores below, no sources
    model = load_trained_model(result.run_dir, device="cpu")
    assert model.meta.frame_intrinsics == [Intrinsics.from_json(f) for f in tf["frames"]]
    own = evaluate(model, scene / "transforms.json")["mean"]["psnr"]
    # the same frames said to share the new views' camera: what a model that ignored the rig would match
    view = model.meta.intrinsics.to_json()
    shared = {**tf, "frames": [{**f, **view} for f in tf["frames"]]}
    write_json(scene / "shared_camera.json", shared)
    wrong = evaluate(model, scene / "shared_camera.json")["mean"]["psnr"]
    print(f"rig training views: {own:.2f} dB at their own cameras, {wrong:.2f} dB at the view camera")
    assert own > wrong + 3.0
