"""The subject's silhouettes (`nsff_core.subject.segment`) against numbers worked by hand and a moving square."""
import numpy as np
import pytest

from nsff_core.cameras import Intrinsics, look_at
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.masks import iou
from nsff_core.prepare.options import SubjectBox
from nsff_core.subject import placement as pl
from nsff_core.subject import segment as sg

INTR = Intrinsics(80.0, 80.0, 48.0, 36.0, 96, 72)


def _arc(target, degrees: float, n: int = 9, radius: float = 4.0) -> np.ndarray:
    """n cameras on a horizontal arc of `degrees` around `target`, each looking at it: [n, 4, 4]."""
    a = np.radians(np.linspace(-degrees / 2, degrees / 2, n))
    return np.stack([look_at(target + radius * np.array([np.sin(t), 0.3, np.cos(t)]), target) for t in a])


def test_fixation_of_cameras_aimed_at_a_known_point():
    P = np.array([1.0, 2.0, 3.0])
    fix = sg.fixation(_arc(P, 100.0))
    np.testing.assert_allclose(fix.point, P, atol=1e-9)
    # the directions from P to the cameras: the arc's ends, 100 degrees apart in azimuth, both at the same
    # elevation (0.3 / 1 rise): cos = (cos 100 + 0.09) / 1.09
    assert fix.sweep_deg == pytest.approx(np.degrees(np.arccos((np.cos(np.radians(100)) + 0.09) / 1.09)), abs=1e-6)
    assert fix.rms < 1e-9
    # its projection is the principal point of every camera
    for c in _arc(P, 100.0):
        np.testing.assert_allclose(pl.project(P, c, INTR), [48.0, 36.0], atol=1e-9)
    # cameras looking away from the circle's centre: their axes meet behind them
    away = _arc(P, 100.0)
    away[:, :3, 2] *= -1
    away[:, :3, 0] *= -1
    assert sg.fixation(away) is None


def test_warp_carries_a_mask_by_its_flow():
    mask = np.zeros((20, 30), bool)
    mask[5:10, 8:14] = True
    flow = np.zeros((20, 30, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, -2.0  # each pixel of this frame lands 3 right, 2 up in the neighbour
    out = sg.warp(mask, flow)
    want = np.zeros_like(mask)
    want[7:12, 5:11] = True  # so the neighbour's square appears 3 left and 2 down here
    np.testing.assert_array_equal(out, want)


def test_apart_separates_another_surface_by_its_flow():
    H, W = 40, 50
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    flow = np.zeros((H, W, 2))
    flow[..., 0], flow[..., 1] = 5.0, 0.0  # the background sweeps by
    core = (gx - 25) ** 2 + (gy - 20) ** 2 < 8 ** 2
    subject = (gx - 25) ** 2 + (gy - 20) ** 2 < 12 ** 2
    # the subject turns: a small rotation about its centre (an affine flow), no translation
    flow[subject, 0] = -0.02 * (gy[subject] - 20)
    flow[subject, 1] = 0.02 * (gx[subject] - 25)
    np.testing.assert_array_equal(sg.apart(flow, core), ~subject)


def _square_clip(n: int = 10, size: int = 20, step=(2, 1), seed: int = 0, camouflaged: bool = False):
    """n frames [72, 96, 3] uint8 of a red textured square moving `step` px a frame over a blue-green textured
    background, with the true squares [n, 72, 96] and the exact flows to the previous and next frames."""
    rng = np.random.default_rng(seed)
    H, W = INTR.height, INTR.width
    bg = np.stack([rng.integers(0, 60, (H, W)), rng.integers(80, 200, (H, W)), rng.integers(120, 255, (H, W))], -1)
    tex = np.stack([rng.integers(170, 255, (size, size)), rng.integers(20, 90, (size, size)),
                    rng.integers(0, 60, (size, size))], -1)
    if camouflaged:  # the square's texture drawn as the background's: only its motion sets it apart
        tex = np.stack([rng.integers(0, 60, (size, size)), rng.integers(80, 200, (size, size)),
                        rng.integers(120, 255, (size, size))], -1)
    images, truth = [], np.zeros((n, H, W), bool)
    for k in range(n):
        x, y = 10 + step[0] * k, 12 + step[1] * k
        img = bg.copy()
        img[y:y + size, x:x + size] = tex
        truth[k, y:y + size, x:x + size] = True
        images.append(img.astype(np.uint8))
    to_previous, to_next = [None] * n, [None] * n
    for k in range(n):
        for flows, sign, ok in ((to_previous, -1, k > 0), (to_next, 1, k < n - 1)):
            if ok:
                f = np.zeros((H, W, 2), np.float32)
                f[truth[k]] = (sign * step[0], sign * step[1])  # the square moves; the background does not
                flows[k] = f
    return images, truth, to_previous, to_next


def test_grabcut_seeded_by_a_box_follows_a_moving_square():
    images, truth, to_previous, to_next = _square_clip()
    ys, xs = np.nonzero(truth[4])
    seed = sg.grabcut_box(images[4], (xs.min() - 4, ys.min() - 4, xs.max() + 5, ys.max() + 5))
    assert iou(seed, truth[4]) >= 0.95
    masks = sg.propagate(images, {4: seed}, to_previous, to_next)
    ious = [iou(m, t) for m, t in zip(masks, truth)]
    assert min(ious) >= 0.9, ious


def test_a_box_around_a_mover_camouflaged_by_its_backdrop_takes_what_moves_in_it():
    """A square textured as its background: GrabCut in a box around it takes the whole box for background, so
    the box's seed is the moving component inside it (the frame's motion mask), and the subject is followed
    through the clip. A box around no mover on that backdrop gives no subject, and segment says why."""
    images, truth, to_previous, to_next = _square_clip(n=9, camouflaged=True)
    ys, xs = np.nonzero(truth[4])
    box = (xs.min() - 6, ys.min() - 6, xs.max() + 7, ys.max() + 7)
    assert sg.grabcut_box(images[4], box).sum() < sg.MIN_PX  # what the fallback is for
    motion = [sg.cv2.dilate(t.astype(np.uint8), sg._disc(2)).astype(bool) for t in truth]
    seed, by = sg.box_seed(images[4], box, motion[4], to_next[4])
    assert by == "motion" and iou(seed, truth[4]) >= 0.7
    cams = _arc(np.array([0.0, 0.0, -5.0]), 40.0, n=9)
    masks, found = sg.segment(images, cams, [INTR] * 9, motion, to_previous, to_next, (4, box), grown_px=2)
    assert found["seed"] == "box" and found["box_by"] == "motion" and found["subject_fraction"] > 0
    assert min(iou(m, t) for m, t in zip(masks, truth)) >= 0.6, [iou(m, t) for m, t in zip(masks, truth)]
    empty = (60, 40, 90, 68)  # right and below of where the square goes
    assert not any(t[40:68, 60:90].any() for t in truth)
    masks, found = sg.segment(images, cams, [INTR] * 9, motion, to_previous, to_next, (4, empty), grown_px=2)
    assert masks is None and found["seed"] == "none" and "draw it closer" in found["why_none"], found


def test_a_square_that_outruns_its_flow_is_found_by_its_motion_mask():
    """The flow missed the square (zero everywhere, as a classical flow does on a fast mover); the motion masks,
    grown by 2 px as prepare grows them, anchor each frame's guess."""
    images, truth, to_previous, to_next = _square_clip(step=(4, 2))
    zero = [None if f is None else np.zeros_like(f) for f in to_previous]
    motion = [sg.cv2.dilate(t.astype(np.uint8), sg._disc(2)).astype(bool) for t in truth]
    masks = sg.propagate(images, {0: truth[0]}, zero, [None if f is None else np.zeros_like(f) for f in to_next],
                         motion, grown_px=2)
    ious = [iou(m, t) for m, t in zip(masks, truth)]
    assert min(ious) >= 0.85, ious


def test_a_guess_is_anchored_to_the_motion_component_that_holds_it():
    old, new = np.zeros((40, 60), bool), np.zeros((40, 60), bool)
    old[10:22, 10:22], new[13:25, 16:28] = True, True
    grown = sg.cv2.dilate(new.astype(np.uint8), sg._disc(2)).astype(bool)
    # the grown component holds (22 - 14) * (22 - 11) = 88 of the guess's 144 pixels: over half
    np.testing.assert_array_equal(sg.anchored(old, 144, grown, 2), new)  # shrunk back: the square itself
    # a component three times the subject's size is something else: the guess stays
    big = sg.cv2.dilate(grown.astype(np.uint8), sg._disc(6)).astype(bool)
    np.testing.assert_array_equal(sg.anchored(old, 144, big, 2), old)
    # one that holds too little of the guess too
    far = np.roll(grown, 12, axis=1)
    np.testing.assert_array_equal(sg.anchored(old, 144, far, 2), old)


def test_segment_says_why_it_found_no_subject():
    images, truth, to_previous, to_next = _square_clip(n=9)
    narrow = _arc(np.array([0.0, 0.0, -5.0]), 10.0)  # a 10-degree arc tells nothing of where it aims
    masks, found = sg.segment(images, narrow, [INTR] * 9, list(truth), to_previous, to_next)
    assert masks is None and found["seed"] == "none" and "do not aim" in found["why_none"]
    # the studio's box is taken whatever the cameras do
    ys, xs = np.nonzero(truth[2])
    masks, found = sg.segment(images, narrow, [INTR] * 9, list(truth), to_previous, to_next,
                              (2, (xs.min() - 4, ys.min() - 4, xs.max() + 5, ys.max() + 5)))
    assert found["seed"] == "box" and found["seed_frame"] == 2 and found["box_by"] == "grabcut"
    assert min(iou(m, t) for m, t in zip(masks, truth)) >= 0.9


def test_subject_box_checks_and_scales():
    box = SubjectBox(1.5, 0.25, 0.5, 0.75, 1.0)
    box.validate()
    assert box.pixels(96, 72) == (24, 36, 72, 72)
    for bad in (SubjectBox(-1, 0.1, 0.1, 0.5, 0.5), SubjectBox(0, 0.5, 0.1, 0.4, 0.5),
                SubjectBox(0, 0.1, 0.1, 1.5, 0.5)):
        with pytest.raises(PrepareError, match="TIME,X0,Y0,X1,Y1"):
            bad.validate()


def test_propagation_fills_each_gap_from_the_nearer_anchor():
    images, truth, to_previous, to_next = _square_clip(n=10)
    wrong = np.zeros_like(truth[0])
    wrong[:8, :8] = True  # an anchor elsewhere: frames nearer it take its (wrong) silhouette
    masks = sg.propagate(images, {2: truth[2], 9: wrong}, to_previous, to_next)
    assert all(iou(masks[k], truth[k]) >= 0.9 for k in range(0, 6))  # 0-1 before 2, 3-5 the nearer half
    assert all(iou(masks[k], truth[k]) < 0.2 for k in range(6, 10))


def test_level_with_finds_the_surface_at_the_fixation_depth():
    H, W = 60, 80
    gx, gy = np.meshgrid(np.arange(W), np.arange(H))
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 6.0  # the background sweeps by
    disc = (gx - 40) ** 2 + (gy - 30) ** 2 < 10 ** 2
    flow[disc] = (0.3, -0.2)  # the subject the cameras circle barely moves
    np.testing.assert_array_equal(sg.level_with(flow, np.array([40.5, 30.5])), disc)
    assert sg.level_with(flow, np.array([5.5, 5.5])) is None  # the background: it reaches the border
