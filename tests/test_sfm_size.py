"""The frames COLMAP reads and its reconstruction brought to the working size (`nsff_core.prepare.sfm`)."""
import numpy as np

from nsff_core.cameras import Intrinsics, project
from nsff_core.prepare.sfm import SFM_MAX_HEIGHT, SfmResult, sfm_size


def test_sfm_reads_the_source_size_up_to_its_cap_never_below_the_working_size():
    assert SFM_MAX_HEIGHT == 720
    assert sfm_size((1920, 1080), (512, 288)) == (1280, 720)
    assert sfm_size((640, 360), (512, 288)) == (640, 360)
    assert sfm_size((160, 90), (86, 48)) == (160, 90)
    assert sfm_size((368, 480), (220, 288)) == (368, 480)
    assert sfm_size((512, 288), (512, 288)) == (512, 288)  # the clip is no larger than the working size


def test_a_reconstruction_scaled_to_the_working_size():
    intr = Intrinsics(100.0, 100.0, 80.0, 45.0, 160, 90)
    uv = np.array([[80.0, 45.0], [0.0, 0.0], [160.0, 90.0], [20.0, 70.0]])
    c2w = np.eye(4)
    res = SfmResult({"a.png": c2w}, intr, 0.05, np.zeros((4, 3)), np.zeros((4, 3), np.uint8),
                    np.array([1.0, 2.0, 0.5, 0.0]), {"a.png": (uv, np.arange(4))}, 1.0)
    small = res.scaled(86, 48)
    sx, sy = 86 / 160, 48 / 90
    # by hand: the centre (80, 45) -> (43, 24); the corners (0, 0) and (160, 90) -> (0, 0) and (86, 48)
    np.testing.assert_allclose(small.observations["a.png"][0],
                               [[43.0, 24.0], [0.0, 0.0], [86.0, 48.0], [20 * sx, 70 * sy]])
    assert (small.intrinsics.width, small.intrinsics.height) == (86, 48)
    np.testing.assert_allclose([small.intrinsics.fx, small.intrinsics.fy, small.intrinsics.cx, small.intrinsics.cy],
                               [53.75, 100 * 48 / 90, 43.0, 24.0])
    assert small.k1 == 0.05  # radial distortion acts on normalised coordinates
    np.testing.assert_allclose(small.mean_reprojection_error, (sx + sy) / 2)
    np.testing.assert_allclose(small.point_errors, np.array([1.0, 2.0, 0.5, 0.0]) * (sx + sy) / 2)
    # a point projects where its observation was scaled to, in the scaled camera
    X = np.array([[0.3, -0.2, -2.0]])  # OpenGL: in front of the camera along -z
    big_uv, _ = project(X, c2w, intr.matrix())
    small_uv, _ = project(X, c2w, small.intrinsics.matrix())
    np.testing.assert_allclose(small_uv, big_uv * [sx, sy])
    assert res.intrinsics.width == 160 and res.observations["a.png"][0][0, 0] == 80.0  # the original is kept
