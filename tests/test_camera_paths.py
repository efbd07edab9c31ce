"""Camera paths: nerfstudio JSON round trips and validation (camera_paths), and preset shots built from jittered
captured cameras (shots)."""
import copy
import json
import math

import numpy as np
import pytest

from nsff_core.camera_paths import (
    CameraPath,
    CameraPathError,
    parse_camera_path,
    read_camera_path,
    scene_cameras,
    write_camera_path,
)
from nsff_core.cameras import Intrinsics, look_at, project
from nsff_core.shots import SHOT_PRESETS, Shot, focus_point, looks_at_focus, shot_path

# height 100, fy 50: vertical fov = 2 atan(100 / (2 * 50)) = 2 atan(1) = 90 degrees
INTR = Intrinsics(50.0, 50.0, 60.0, 50.0, 120, 100)
R = 4.0  # capture radius
ARC_DEG = 40.0


def arc_capture(n=20, noise=0.03, seed=0):
    """n cameras on a 40-degree arc of radius 4 around the origin, in time order, with jittered eyes and aims."""
    rng = np.random.default_rng(seed)
    th = np.radians(np.linspace(-ARC_DEG / 2, ARC_DEG / 2, n))
    eyes = R * np.stack([np.sin(th), np.zeros(n), np.cos(th)], 1) + rng.normal(0, noise, (n, 3))
    aims = rng.normal(0, noise, (n, 3))
    c2w = np.stack([look_at(e, a) for e, a in zip(eyes, aims)])
    return c2w, np.linspace(0.0, 1.0, n)


def azimuth_deg(p):
    """Angle about the y axis, 0 at +z, increasing towards +x: the capture runs from -20 to +20."""
    return np.degrees(np.arctan2(p[..., 0], p[..., 2]))


def turn_angles_deg(c):
    """Angle between consecutive steps of a polyline c [F, 3]: 0 on a straight line, large where it zigzags."""
    d = np.diff(c, axis=0)
    cos = (d[1:] * d[:-1]).sum(1) / (np.linalg.norm(d[1:], axis=1) * np.linalg.norm(d[:-1], axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def nerfstudio_dict():
    """A path as nerfstudio's viewer exports it (viewer-only entries included), two cameras."""
    return {
        "keyframes": [{"matrix": "[1,0,0,0,0,1,0,0,0,0,1,0,0,0,2,1]", "fov": 90, "aspect": 1.5,
                       "properties": "[[\"FOV\",90],[\"NAME\",\"Camera 0\"],[\"TIME\",0]]"}],
        "camera_type": "perspective",
        "render_height": 100,
        "render_width": 150,
        "camera_path": [
            # at (0, 0, 2) looking down -z at the origin
            {"camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 2, 0, 0, 0, 1],
             "fov": 90, "aspect": 1.5, "render_time": 0.0},
            # rotated +90 degrees about y (its -z axis is world -x), at (2, 0, 0): looking at the origin too
            {"camera_to_world": [0, 0, 1, 2, 0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 0, 1],
             "fov": 60, "aspect": 1.5, "render_time": 1.0},
        ],
        "fps": 24,
        "seconds": 0.08333333333333333,
        "smoothness_value": 0.5,
        "is_cycle": False,
        "crop": None,
    }


# ---------------------------------------------------------------------------------------------- JSON


def test_nerfstudio_path_parses_with_its_intrinsics():
    cp = parse_camera_path(nerfstudio_dict())
    assert (len(cp), cp.width, cp.height, cp.fps) == (2, 150, 100, 24.0)
    k0, k1 = cp.intrinsics(0), cp.intrinsics(1)
    # fov 90, height 100: f = 50 / tan(45) = 50; fov 60: f = 50 / tan(30) = 50 sqrt(3); centre (75, 50)
    assert (k0.fx, k0.fy, k0.cx, k0.cy, k0.width, k0.height) == pytest.approx((50, 50, 75, 50, 150, 100))
    assert (k1.fx, k1.fy) == pytest.approx((50 * math.sqrt(3), 50 * math.sqrt(3)))
    np.testing.assert_array_equal(cp.times, [0.0, 1.0])
    # row-major: the translation is the last column, entries 3, 7, 11
    np.testing.assert_array_equal(cp.c2w[0][:3, 3], [0, 0, 2])
    np.testing.assert_array_equal(cp.c2w[1][:3, 3], [2, 0, 0])
    # both cameras look at the origin, so it lands on the image centre
    for i, k in enumerate((k0, k1)):
        uv, z = project(np.zeros((1, 3)), cp.c2w[i], k.matrix())
        np.testing.assert_allclose(uv, [[75, 50]], atol=1e-9)
        np.testing.assert_allclose(z, [2.0])


def test_round_trip_through_json_text_and_file(tmp_path):
    c2w, times = arc_capture()
    cp = shot_path(Shot("slowmo", frames=7, fps=24.0), c2w, times, INTR)
    d = cp.to_json()
    assert d["camera_type"] == "perspective" and (d["render_width"], d["render_height"]) == (120, 100)
    assert d["seconds"] == pytest.approx(7 / 24)
    assert all(len(c["camera_to_world"]) == 16 and c["aspect"] == pytest.approx(1.2) for c in d["camera_path"])
    assert parse_camera_path(json.loads(json.dumps(d))) == cp
    write_camera_path(tmp_path / "paths" / "p.json", cp)
    back = read_camera_path(tmp_path / "paths" / "p.json")
    assert back == cp
    np.testing.assert_array_equal(back.c2w, cp.c2w)  # == compares arrays exactly; say so once explicitly
    assert back != shot_path(Shot("bullet", frames=7, fps=24.0), c2w, times, INTR)


def test_nested_4x4_matrix_and_small_aspect_rounding_are_accepted():
    d = nerfstudio_dict()
    flat = d["camera_path"][1]["camera_to_world"]
    d["camera_path"][1]["camera_to_world"] = [flat[r * 4:(r + 1) * 4] for r in range(4)]
    d["camera_path"][0]["aspect"] = 1.5 * 1.005  # within 1%: rounding in a viewer, not a different shape
    del d["camera_path"][1]["aspect"]
    cp = parse_camera_path(d)
    np.testing.assert_array_equal(cp.c2w[1].reshape(-1), flat)


def _set(path, value):
    """A mutation of nerfstudio_dict(): d[k1][k2]... = value, or delete that entry when value is _DELETE."""
    def mutate(d):
        *head, last = path
        for k in head:
            d = d[k]
        if value is _DELETE:
            del d[last]
        else:
            d[last] = value
    return mutate


_DELETE = object()
ROT_ONLY = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 2]

INVALID = [
    (_set(["camera_path"], _DELETE), "camera_path"),
    (_set(["camera_path"], {"0": {}}), "camera_path"),
    (_set(["camera_path"], []), "camera_path"),
    (_set(["camera_path", 1], "camera"), "camera_path[1]"),
    (_set(["render_width"], 0), "render_width"),
    (_set(["render_width"], 150.5), "render_width"),
    (_set(["render_width"], True), "render_width"),
    (_set(["render_width"], "150"), "render_width"),
    (_set(["render_width"], 100000), "render_width"),
    (_set(["render_width"], 151), "render_width"),  # odd: H.264 yuv420p cannot hold it
    (_set(["render_height"], -100), "render_height"),
    (_set(["render_height"], _DELETE), "render_height"),
    (_set(["fps"], 0), "fps"),
    (_set(["fps"], -24), "fps"),
    (_set(["fps"], float("nan")), "fps"),
    (_set(["fps"], _DELETE), "fps"),
    (_set(["camera_type"], "fisheye"), "camera_type"),
    (_set(["camera_path", 1, "camera_to_world"], _DELETE), "camera_path[1].camera_to_world"),
    (_set(["camera_path", 1, "camera_to_world"], ROT_ONLY[:11] + [0, 0, 0, 1]), "camera_path[1].camera_to_world"),
    (_set(["camera_path", 1, "camera_to_world"], ROT_ONLY + [0, 0, 0, 1, 0]), "camera_path[1].camera_to_world"),
    (_set(["camera_path", 1, "camera_to_world"], ROT_ONLY[:11] + [float("nan"), 0, 0, 0, 1]),
     "camera_path[1].camera_to_world"),
    (_set(["camera_path", 1, "camera_to_world"], ROT_ONLY[:11] + ["2", 0, 0, 0, 1]), "camera_path[1].camera_to_world"),
    (_set(["camera_path", 1, "camera_to_world"], ROT_ONLY + [0, 0, 1, 1]), "camera_path[1].camera_to_world"),
    (_set(["camera_path", 1, "camera_to_world"], "identity"), "camera_path[1].camera_to_world"),
    # scale 2 baked into the rotation
    (_set(["camera_path", 1, "camera_to_world"], [2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 2, 0, 0, 0, 1]),
     "camera_path[1].camera_to_world"),
    # orthonormal but a mirror (det -1)
    (_set(["camera_path", 1, "camera_to_world"], [-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 2, 0, 0, 0, 1]),
     "camera_path[1].camera_to_world"),
    # a 4x4 list of rows with a short row
    (_set(["camera_path", 1, "camera_to_world"], [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 2], [0, 0, 0, 1]]),
     "camera_path[1].camera_to_world"),
    # 0.01 rad off orthonormal in one entry: |R^T R - I| ~ 1e-2 > 1e-3
    (_set(["camera_path", 1, "camera_to_world"], [1, 0.01, 0, 0, 0, 1, 0, 0, 0, 0, 1, 2, 0, 0, 0, 1]),
     "camera_path[1].camera_to_world"),
    (_set(["camera_path", 1, "fov"], 0), "camera_path[1].fov"),
    (_set(["camera_path", 1, "fov"], 180), "camera_path[1].fov"),
    (_set(["camera_path", 1, "fov"], -30), "camera_path[1].fov"),
    (_set(["camera_path", 1, "fov"], _DELETE), "camera_path[1].fov"),
    (_set(["camera_path", 1, "render_time"], _DELETE), "camera_path[1].render_time"),
    (_set(["camera_path", 1, "render_time"], 1.5), "camera_path[1].render_time"),
    (_set(["camera_path", 1, "render_time"], -0.1), "camera_path[1].render_time"),
    (_set(["camera_path", 1, "render_time"], float("inf")), "camera_path[1].render_time"),
    (_set(["camera_path", 1, "render_time"], "0.5"), "camera_path[1].render_time"),
    (_set(["camera_path", 1, "aspect"], -1.5), "camera_path[1].aspect"),
    (_set(["camera_path", 1, "aspect"], 1.5 * 1.02), "camera_path[1].aspect"),  # 2% off 150 / 100
    (_set(["camera_path", 1, "aspect"], 16 / 9), "camera_path[1].aspect"),
]


@pytest.mark.parametrize("mutate,field", INVALID, ids=[f"{i}-{f}" for i, (_, f) in enumerate(INVALID)])
def test_invalid_paths_name_the_bad_field(mutate, field):
    d = copy.deepcopy(nerfstudio_dict())
    parse_camera_path(copy.deepcopy(d))  # the unmutated path is fine: the mutation is what fails
    mutate(d)
    with pytest.raises(CameraPathError) as e:
        parse_camera_path(d)
    assert e.value.field == field
    assert str(e.value).startswith(field + ": ") and len(e.value.message) > 10


def test_top_level_must_be_an_object():
    with pytest.raises(CameraPathError) as e:
        parse_camera_path([nerfstudio_dict()])
    assert e.value.field == ""


def test_missing_render_time_says_how_to_fix_it_and_a_default_fills_it():
    d = nerfstudio_dict()
    del d["camera_path"][0]["render_time"]
    with pytest.raises(CameraPathError) as e:
        parse_camera_path(d)
    assert e.value.field == "camera_path[0].render_time" and "[0, 1]" in str(e.value)
    cp = parse_camera_path(d, default_time=0.25)
    np.testing.assert_array_equal(cp.times, [0.25, 1.0])  # only the missing one is filled


def test_bad_json_file_is_a_camera_path_error(tmp_path):
    p = tmp_path / "path.json"
    p.write_text('{"camera_path": [')
    with pytest.raises(CameraPathError) as e:
        read_camera_path(p)
    assert e.value.field == "" and "JSON" in str(e.value)


# ------------------------------------------------------------------------------------------- presets


def test_focus_point_is_where_exact_axes_meet():
    target = np.array([1.0, 2.0, 3.0])
    eyes = np.array([[5.0, 2.0, 3.0], [1.0, 2.0, 8.0], [4.0, 5.0, 6.0]])
    c2w = np.stack([look_at(e, target) for e in eyes])
    np.testing.assert_allclose(focus_point(c2w), target, atol=1e-9)


def test_focus_point_of_parallel_axes_is_ahead_of_the_cameras():
    # three cameras side by side all looking down -z: no meeting point; the fallback is the mean centre moved
    # along the view by the cameras' spread (max distance from the mean centre = 1)
    c2w = np.stack([np.eye(4)] * 3)
    c2w[:, 0, 3] = [-1.0, 0.0, 1.0]
    np.testing.assert_allclose(focus_point(c2w), [0.0, 0.0, -1.0], atol=1e-12)


def view_angles_deg(c2w, focus):
    """Angle of each camera's direction to the focus, c2w [N, 4, 4], from the mean such direction."""
    d = focus - c2w[:, :3, 3]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mean = d.mean(0) / np.linalg.norm(d.mean(0))
    return np.degrees(np.arccos(np.clip(d @ mean, -1, 1)))


def test_bullet_sweeps_the_seen_arc_at_frozen_time_looking_at_the_focus():
    c2w, times = arc_capture()
    cp = shot_path(Shot("bullet", frames=60, time=0.3), c2w, times, INTR)
    assert len(cp) == 60 and (cp.width, cp.height) == (120, 100)
    np.testing.assert_array_equal(cp.times, np.full(60, 0.3))
    np.testing.assert_allclose(cp.fov_deg, 90.0)

    focus = focus_point(c2w)
    assert np.linalg.norm(focus) < 0.1  # the cameras aimed at the origin give or take 0.03
    for i in range(len(cp)):
        uv, z = project(focus[None], cp.c2w[i], cp.intrinsics(i).matrix())
        np.testing.assert_allclose(uv, [[60.0, 50.0]], atol=1e-6)
        assert z[0] > 0
        # up stays up: the image y axis is the world's y axis tilted by at most the elevation of the focus
        assert cp.c2w[i][1, 1] > 0.99

    # by default it sweeps exactly the azimuths the capture saw (-20 -> +20, give or take the jitter's 0.4
    # degrees), one way, in capture order, on the captured orbit of radius 4
    az = azimuth_deg(cp.c2w[:, :3, 3])
    az_in = azimuth_deg(c2w[:, :3, 3])
    assert abs(az[0] - az_in.min()) < 0.5 and abs(az[-1] - az_in.max()) < 0.5
    assert np.all(np.diff(az) > 0)
    np.testing.assert_allclose(np.linalg.norm(cp.c2w[:, :3, 3], axis=1), R, rtol=0.02)

    # extend 0.15 of the 40 seen degrees is 6 degrees past each end, at the same distance
    wide = azimuth_deg(shot_path(Shot("bullet", frames=60, extend=0.15), c2w, times, INTR).c2w[:, :3, 3])
    assert 5.0 < az_in.min() - wide[0] < 7.0 and 5.0 < wide[-1] - az_in.max() < 7.0
    assert np.all(np.diff(wide) > 0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bullet_is_smooth_on_jittered_cameras(seed):
    c2w, times = arc_capture(noise=0.03, seed=seed)
    c = shot_path(Shot("bullet", frames=60, extend=0.15), c2w, times, INTR).c2w[:, :3, 3]
    # a circle sampled 60 times over 40 * 1.3 = 52 degrees turns 52 / 59 = 0.88 degrees per step; constant speed
    # means equal steps. The jittered input turns by tens of degrees per step (checked below, so this can fail).
    assert turn_angles_deg(c).max() < 3 * 52 / 59
    steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert steps.max() / steps.min() < 1.01
    second = np.linalg.norm(np.diff(c, 2, axis=0), axis=1)
    assert second.max() < 3 * steps.mean() * np.radians(52 / 59)  # |c''| = |c'| x turn rate on a circle
    assert turn_angles_deg(c2w[:, :3, 3]).max() > 10


def test_bullet_without_extension_ends_at_the_capture_ends():
    c2w, times = arc_capture(noise=0.0)
    cp = shot_path(Shot("bullet", frames=30, extend=0.0), c2w, times, INTR)
    # noise-free arc: the sweep starts and ends at the first and last captured centres
    np.testing.assert_allclose(cp.c2w[0][:3, 3], c2w[0][:3, 3], atol=1e-6)
    np.testing.assert_allclose(cp.c2w[-1][:3, 3], c2w[-1][:3, 3], atol=1e-6)


def test_bullet_stays_inside_a_back_and_forth_capture():
    """A handheld clip that goes back and forth (issue 20: 10 units of span, 34 travelled): the sweep covers
    the seen azimuths once, monotonic, and never leaves them or turns further from the subject than the
    capture did. Measured along the distance travelled, it went three times past the ends."""
    rng = np.random.default_rng(3)
    # azimuth over time: -15 -> +15 -> -5 -> +10 degrees, 60 frames, radius 4 with 0.03 jitter
    th = np.radians(np.interp(np.linspace(0, 3, 60), [0, 1, 2, 3], [-15.0, 15.0, -5.0, 10.0]))
    eyes = R * np.stack([np.sin(th), np.zeros_like(th), np.cos(th)], 1) + rng.normal(0, 0.03, (60, 3))
    c2w = np.stack([look_at(e, a) for e, a in zip(eyes, rng.normal(0, 0.03, (60, 3)))])
    travelled = np.linalg.norm(np.diff(eyes, axis=0), axis=1).sum()
    assert travelled > 2.5 * R * np.radians(30)  # the capture did go back and forth
    cp = shot_path(Shot("bullet", frames=48), c2w, np.linspace(0, 1, 60), INTR)
    az, az_in = azimuth_deg(cp.c2w[:, :3, 3]), azimuth_deg(c2w[:, :3, 3])
    assert np.all(np.diff(az) > 0)  # the net direction of the capture (-15 -> +10) and no backing up
    assert az_in.min() - 0.1 <= az.min() and az.max() <= az_in.max() + 0.1
    assert az[0] - az_in.min() < 0.5 and az_in.max() - az[-1] < 0.5  # ... and all of the seen span
    focus = focus_point(c2w)
    assert view_angles_deg(cp.c2w, focus).max() <= view_angles_deg(c2w, focus).max() + 0.5
    np.testing.assert_allclose(np.linalg.norm(cp.c2w[:, :3, 3] - focus, axis=1), R, rtol=0.02)


def test_bullet_of_a_sideways_dolly_stays_on_its_track():
    """A straight sideways dolly looking ahead: the least-squares focus of its parallel axes is 1 unit ahead of
    the middle, 45 degrees off the end cameras' axes, so the capture did not circle it: the sweep runs the
    track end to end in capture order, looking ahead as the captured cameras did (turned to that focus it
    would look 45 degrees away from anything the clip saw)."""
    x = np.linspace(-1.0, 1.0, 12)
    c2w = np.stack([np.eye(4)] * 12)
    c2w[:, 0, 3] = x
    assert not looks_at_focus(c2w, focus_point(c2w), np.array([0.0, 1.0, 0.0]), INTR)
    cp = shot_path(Shot("bullet", frames=20), c2w, np.linspace(0, 1, 12), INTR)
    np.testing.assert_allclose(cp.c2w[:, :3, 3], np.stack([np.linspace(-1, 1, 20), np.zeros(20), np.zeros(20)], 1),
                               atol=1e-9)
    np.testing.assert_allclose(cp.c2w[:, :3, :3], np.repeat(np.eye(3)[None], 20, axis=0), atol=1e-9)
    # an arc aimed at its centre did circle it
    arc, _ = arc_capture()
    assert looks_at_focus(arc, focus_point(arc), np.array([0.0, 1.0, 0.0]), INTR)


def test_bullet_of_a_tracking_shot_looks_where_the_capture_looked():
    """A camera walking along x and back a little while it pans away from its path (its heading turning 30
    degrees, the axes diverging: they meet behind the cameras): each path camera's orientation is a blend of
    the captured ones near it, so it never looks further off than the capture did."""
    n = 40
    walk = np.interp(np.linspace(0, 2, n), [0, 1, 2], [0.0, 3.0, 2.0])
    yaw = np.radians(np.interp(walk, [0.0, 3.0], [15.0, -15.0]))
    c2w = np.stack([np.eye(4)] * n)
    c2w[:, 0, 3] = walk
    c2w[:, 0, 0], c2w[:, 0, 2], c2w[:, 2, 0], c2w[:, 2, 2] = np.cos(yaw), np.sin(yaw), -np.sin(yaw), np.cos(yaw)
    cp = shot_path(Shot("bullet", frames=30), c2w, np.linspace(0, 1, n), INTR)
    c = cp.c2w[:, :3, 3]
    assert np.all(np.diff(c[:, 0]) > 0) and abs(c[0, 0]) < 1e-6 and abs(c[-1, 0] - walk.max()) < 1e-6
    yaw_out = np.degrees(np.arctan2(cp.c2w[:, 0, 2], cp.c2w[:, 0, 0]))
    assert np.all(np.diff(yaw_out) < 0) and -15.0 - 1e-6 <= yaw_out.min() and yaw_out.max() <= 15.0 + 1e-6
    assert yaw_out[0] > 10 and yaw_out[-1] < -10  # most of the pan, smoothed a little at the ends
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", cp.c2w[:, :3, :3], cp.c2w[:, :3, :3]),
                               np.repeat(np.eye(3)[None], 30, axis=0), atol=1e-9)


def test_bullet_of_a_track_that_hooks_back_keeps_to_its_longest_pass():
    """A camera that walks 60 frames along x looking ahead (-z), then swings back along a line 3 units behind
    in 15 fast frames (as the shared skate clip's last frames do): sweeping the main axis of all of them would
    cross the unseen space between the two lines. The sweep keeps to the long pass."""
    first = np.stack([np.linspace(0.0, 6.0, 60), np.zeros(60), np.zeros(60)], 1)
    hook = np.stack([np.linspace(6.0, -4.0, 15), np.zeros(15), np.linspace(0.5, 3.0, 15)], 1)
    c2w = np.stack([np.eye(4)] * 75)
    c2w[:, :3, 3] = np.concatenate([first, hook])
    c = shot_path(Shot("bullet", frames=40), c2w, np.linspace(0, 1, 75), INTR).c2w[:, :3, 3]
    nearest = np.linalg.norm(c[:, None] - first[None], axis=-1).min(1)
    assert nearest.max() < 0.05
    assert np.all(np.diff(c[:, 0]) > 0) and c[0, 0] < 0.1 and c[-1, 0] > 5.9


def test_slowmo_ramps_time_slowly_along_the_bullet_sweep():
    c2w, times = arc_capture()
    cp = shot_path(Shot("slowmo", frames=40, time=0.2, time_end=0.4), c2w, times, INTR)
    assert cp.times[0] == 0.2 and cp.times[-1] == pytest.approx(0.4)
    assert np.all(np.diff(cp.times) > 0)
    np.testing.assert_allclose(np.diff(cp.times), 0.2 / 39)  # linear
    bullet = shot_path(Shot("bullet", frames=40, time=0.2), c2w, times, INTR)
    np.testing.assert_allclose(cp.c2w, bullet.c2w)
    # default end: a quarter of the clip later, clipped to the clip's end
    assert shot_path(Shot("slowmo", time=0.5), c2w, times, INTR).times[-1] == pytest.approx(0.75)
    assert shot_path(Shot("slowmo", time=0.9), c2w, times, INTR).times[-1] == pytest.approx(1.0)


def test_replay_returns_the_inputs_exactly():
    c2w, times = arc_capture(n=13)
    cp = shot_path(Shot("replay", frames=99), c2w, times, INTR)
    assert len(cp) == 13
    np.testing.assert_array_equal(cp.c2w, c2w)
    np.testing.assert_array_equal(cp.times, times)
    np.testing.assert_allclose(cp.fov_deg, 90.0)


def test_spiral_circles_the_mean_centre_at_frozen_time():
    c2w, times = arc_capture()
    cp = shot_path(Shot("spiral", frames=36, time=0.7), c2w, times, INTR)
    np.testing.assert_array_equal(cp.times, np.full(36, 0.7))
    c = cp.c2w[:, :3, 3]
    mean = c2w[:, :3, 3].mean(0)
    off = c - mean
    normal = np.cross(off[:-1], off[1:]).mean(0)
    normal /= np.linalg.norm(normal)
    np.testing.assert_allclose(off @ normal, 0.0, atol=1e-9)  # a loop in a plane through the mean centre
    nxt = np.roll(off, -1, axis=0)  # include the step from the last frame back to the first: a closed loop
    step = np.arctan2(np.cross(off, nxt) @ normal, (off * nxt).sum(1))
    assert np.all(step > 0)  # always the same way round ...
    assert step.sum() == pytest.approx(2 * np.pi)  # ... exactly once
    rad = np.linalg.norm(off, axis=1)
    # the sideways radius is the 90th percentile of sideways offsets, about R sin(18 degrees) = 1.24 on this arc
    assert 1.0 < rad.max() < 1.4 and rad.min() > 0.25 * rad.max() - 1e-9
    # the capture never moved up or down (only 0.03 jitter), so the loop's height is the floor, a quarter of
    # its width, rather than a circle taking the camera where no input camera was
    assert np.ptp(c[:, 1]) / np.ptp(c[:, 0]) == pytest.approx(0.25, abs=0.03)
    focus = focus_point(c2w)
    for i in range(len(cp)):
        uv, _ = project(focus[None], cp.c2w[i], cp.intrinsics(i).matrix())
        np.testing.assert_allclose(uv, [[60.0, 50.0]], atol=1e-6)


@pytest.mark.parametrize("name", SHOT_PRESETS)
def test_every_preset_is_a_valid_nerfstudio_path(name):
    c2w, times = arc_capture()
    cp = shot_path(Shot(name, frames=12, fps=24.0, width=60, height=50), c2w, times, INTR)
    assert (cp.width, cp.height) == (60, 50)
    assert parse_camera_path(json.loads(json.dumps(cp.to_json()))) == cp


def test_times_are_clipped_to_the_clip():
    c2w, times = arc_capture()
    assert np.all(shot_path(Shot("bullet", time=1.5), c2w, times, INTR).times == 1.0)
    assert np.all(shot_path(Shot("spiral", time=-0.5), c2w, times, INTR).times == 0.0)
    out = shot_path(Shot("replay"), c2w, np.linspace(-0.5, 1.5, len(c2w)), INTR).times
    assert out.min() == 0.0 and out.max() == 1.0


def test_unknown_preset_lists_the_valid_ones():
    c2w, times = arc_capture()
    with pytest.raises(ValueError) as e:
        shot_path(Shot("dolly-zoom"), c2w, times, INTR)
    assert all(n in str(e.value) for n in SHOT_PRESETS)


def test_camera_path_checks_shapes():
    with pytest.raises(ValueError):
        CameraPath(10, 10, 30.0, np.eye(4)[None], np.array([50.0, 50.0]), np.array([0.5]))
    with pytest.raises(ValueError):
        CameraPath(10, 10, 0.0, np.eye(4)[None], np.array([50.0]), np.array([0.5]))


# ------------------------------------------------------------------------------------------ scene cameras


def test_scene_cameras_reads_a_transforms_json(tmp_path):
    c2w, times = arc_capture(n=4)
    frames = [{"file_path": f"images/{i:05d}.png", "transform_matrix": c2w[i].tolist(), "time": float(times[i])}
              for i in range(4)]
    frames[1], frames[2] = frames[2], frames[1]  # out of time order in the file: returned in time order
    meta = {"camera_model": "PINHOLE", **INTR.to_json(), "frames": frames}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    for p in (tmp_path / "transforms.json", tmp_path):
        got_c2w, got_t, intr = scene_cameras(p)
        np.testing.assert_array_equal(got_c2w, c2w)
        np.testing.assert_array_equal(got_t, times)
        assert intr == INTR

    # per-frame intrinsics (no shared camera at the top level): the first frame's
    for fr in frames:
        fr.update(INTR.to_json())
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": frames}))
    assert scene_cameras(tmp_path)[2] == INTR

    (tmp_path / "transforms.json").write_text(json.dumps({**INTR.to_json(), "frames": []}))
    with pytest.raises(ValueError, match="frames"):
        scene_cameras(tmp_path)
