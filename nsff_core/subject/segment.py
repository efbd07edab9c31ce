"""The subject's silhouette in every frame: OpenCV's GrabCut seeded on one frame, carried along the clip by the
optical flow and refined by GrabCut again in each frame.

What a bullet-time shot is about need not move in every frame: a subject that stands, jumps and lands is
"motion" only in the air, and an orbit's parallax is flagged as motion on the background (docs/subject.md: on
the studio set prepare's motion masks meet the subject with IoU 0.03). So the subject is found by what the
capture circles, and by the studio's say:

    box        the studio drew a box around the subject in one frame: GrabCut's rectangle there
    fixation   the cameras' optical axes meet (least squares) at a point they turn at least MIN_SWEEP_DEG
               around: the frame whose motion-mask component around that point's projection GrabCut refines
               most faithfully is the seed. The result is the subject only when the point projects into its
               silhouette (grown by a third of its size) in at least ON_FIXATION of the frames: a mover that merely
               crosses the look-at point is not what the capture circles.
    none       neither: no subject layer; textured renders draw the movers from the fields, as before

Each frame's guess is the neighbour's silhouette warped by the flow between them; GrabCut then decides a band
around the guess's outline (its core kept, the far background fixed), with the frame's motion mask as a vote
for the subject inside the band. A refinement that shrinks or grows the guess by more than GROWTH is refused
(GrabCut lost the subject's colours): the warped guess is kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nsff_core.cameras import Intrinsics
from nsff_core.images import to_uint8
from nsff_core.prepare.masks import iou
from nsff_core.subject.masks import components, fill_holes
from nsff_core.subject.placement import nearest_point, project, view_depth

MIN_SWEEP_DEG = 20.0  # a capture turning less around the axes' meeting point does not tell where they aim
ON_FIXATION = 0.6  # the share of frames whose silhouette must hold the fixation point's projection
CORE = 0.5  # of the band: the guess eroded this far is kept as the subject
BAND = 0.15  # GrabCut decides this share of the subject's size (sqrt of its area) either side of the outline
GROWTH = 1.3  # a refinement may change the guess's area by at most this factor
ITERATIONS = 3  # GrabCut's
MIN_PX = 16  # no silhouette is smaller
ANCHOR_OVERLAP = 0.5  # a motion component holding this share of the warped guess is where the subject is
ZERO_PARALLAX = 0.25  # a share of the frame's median parallax: as still as the point the cameras circle
MAX_SEED = 0.25  # a seed region over this share of the frame is a floor or a wall, not a subject
FLOW_APART_PX = 1.0  # a band pixel whose flow differs more from the subject's is another surface


@dataclass(frozen=True)
class Fixation:
    """Where the capture's optical axes meet: X [3] (world), how far around it the cameras turn (degrees), and
    the rms distance of the axes from it (world units)."""

    point: np.ndarray
    sweep_deg: float
    rms: float


def fixation(c2w: np.ndarray) -> Fixation | None:
    """The meeting point of the optical axes of cameras c2w [N, 4, 4] (OpenGL: each looks along its -z), or
    None when it lies behind any camera."""
    X, _, rms = nearest_point(c2w[:, :3, 3], -c2w[:, :3, 2])
    if any(view_depth(X, c) <= 0 for c in c2w):
        return None
    d = c2w[:, :3, 3] - X
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sweep = float(np.degrees(np.arccos(np.clip(d @ d.T, -1.0, 1.0))).max())
    return Fixation(X, sweep, rms)


def _disc(px: float) -> np.ndarray:
    r = max(1, int(round(px)))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _largest(mask: np.ndarray) -> np.ndarray:
    parts = components(mask, 1)
    return fill_holes(parts[0]) if parts else mask


def grabcut_box(image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """image [H, W, 3] float in [0, 1] or uint8, box (x0, y0, x1, y1) pixels -> the subject [H, W] bool
    GrabCut finds inside the box (its largest component, holes filled)."""
    x0, y0, x1, y1 = box
    mask = np.zeros(image.shape[:2], np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(to_uint8(image), mask, (x0, y0, x1 - x0, y1 - y0), bgd, fgd, ITERATIONS, cv2.GC_INIT_WITH_RECT)
    return _largest((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD))


def box_seed(image: np.ndarray, box: tuple[int, int, int, int], motion: np.ndarray,
             flow: np.ndarray | None) -> tuple[np.ndarray, str]:
    """The subject a studio boxed: image [H, W, 3], box (x0, y0, x1, y1) pixels, motion [H, W] bool (the frame's
    motion mask), flow [H, W, 2] to a neighbour or None -> ([H, W] bool, what found it: "grabcut" or "motion").
    GrabCut's silhouette in the box; where GrabCut takes all of the box for background (the same colours inside
    and out: a subject before a busy, textured backdrop), the largest moving component inside the box, refined by
    GrabCut around it; empty where the box holds neither."""
    found = grabcut_box(image, box)
    if found.sum() >= MIN_PX:
        return found, "grabcut"
    x0, y0, x1, y1 = box
    inside = np.zeros_like(motion)
    inside[y0:y1, x0:x1] = True
    parts = components(fill_holes(motion & inside), MIN_PX)
    return (refine(image, parts[0], flow=flow, guard=False) if parts else np.zeros_like(motion)), "motion"


def apart(flow: np.ndarray, core: np.ndarray) -> np.ndarray:
    """[H, W] bool: the pixels whose flow [H, W, 2] to a neighbour departs from the subject's by more than
    FLOW_APART_PX (or three of the core's own median deviations), the subject's flow an affine function of the
    pixel fitted over its core [H, W] bool (it may turn and near the camera): a surface at another depth (what
    a capture circles barely moves in its frames; the background behind it sweeps by)."""
    H, W = core.shape
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    basis = np.stack([gx, gy, np.ones_like(gx)], -1)  # [H, W, 3]
    f = flow.astype(np.float64)
    A = np.linalg.lstsq(basis[core], f[core], rcond=None)[0]  # [3, 2]
    dev = np.linalg.norm(f - basis @ A, axis=-1)
    return dev > max(FLOW_APART_PX, 3.0 * float(np.median(dev[core])))


def refine(image: np.ndarray, guess: np.ndarray, votes: np.ndarray | None = None,
           flow: np.ndarray | None = None, guard: bool = True) -> np.ndarray:
    """GrabCut around a guessed silhouette: image [H, W, 3], guess [H, W] bool, votes [H, W] bool (pixels that
    move: probably the subject where they lie in the band), flow [H, W, 2] the frame's flow to a neighbour ->
    the silhouette [H, W] bool. The guess eroded by the band is kept as subject, what lies beyond three bands as
    background, and so is a band pixel outside the guess whose flow is `apart` from the core's; GrabCut labels
    the rest, on the crop around it. The guess itself comes back when GrabCut's answer changes its area by more
    than GROWTH (a subject's size changes little from one frame to the next), unless `guard` is off."""
    area = int(guess.sum())
    if area < MIN_PX:
        return guess
    band = max(2.0, BAND * np.sqrt(area))
    near = cv2.dilate(guess.astype(np.uint8), _disc(band)).astype(bool)
    reach = cv2.dilate(guess.astype(np.uint8), _disc(3 * band)).astype(bool)
    core = cv2.erode(guess.astype(np.uint8), _disc(CORE * band)).astype(bool)
    trimap = np.full(guess.shape, cv2.GC_BGD, np.uint8)
    trimap[reach] = cv2.GC_PR_BGD
    trimap[guess | (near & votes if votes is not None else guess)] = cv2.GC_PR_FGD
    trimap[core] = cv2.GC_FGD
    if flow is not None and core.sum() >= MIN_PX:
        away = apart(flow, core)
        trimap[away & reach & ~guess] = cv2.GC_BGD
    ys, xs = np.nonzero(reach)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    crop = trimap[y0:y1, x0:x1].copy()
    if not (crop == cv2.GC_BGD).any():  # GrabCut needs background colours: the crop's border is background
        crop[[0, -1], :], crop[:, [0, -1]] = cv2.GC_BGD, cv2.GC_BGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(to_uint8(image)[y0:y1, x0:x1]), crop, None, bgd, fgd, ITERATIONS,
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # one colour everywhere: nothing to model
        return guess
    out = np.zeros_like(guess)
    out[y0:y1, x0:x1] = (crop == cv2.GC_FGD) | (crop == cv2.GC_PR_FGD)
    # a thin bridge to a background patch of the subject's colours is cut before the largest piece is kept
    out = _largest(cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_OPEN, _disc(band / 3)).astype(bool) | core)
    return out if not guard or 1 / GROWTH <= out.sum() / area <= GROWTH else guess


def warp(mask: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """A neighbour's mask [H, W] bool carried into this frame: flow [H, W, 2] (pixels) from this frame to the
    neighbour; each pixel takes the neighbour's value where its flow lands."""
    H, W = mask.shape
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    f = flow.astype(np.float32)
    out = cv2.remap(mask.astype(np.uint8), gx + f[..., 0], gy + f[..., 1], cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(bool)


def anchored(guess: np.ndarray, previous_area: int, motion: np.ndarray | None, grown_px: int) -> np.ndarray:
    """The warped guess [H, W] bool, or the motion mask's component [H, W] that covers it where there is one:
    a subject moving fast outruns the flow (its warped silhouette lags behind), while its motion mask, grown by
    `grown_px` when prepare cleaned it, is where it is. Taken (shrunk back by `grown_px`, holes filled) when it
    holds most of the guess and its area is within GROWTH of the previous silhouette's."""
    if motion is None or not guess.any():
        return guess
    for part in components(fill_holes(motion), MIN_PX):
        if (part & guess).sum() < ANCHOR_OVERLAP * guess.sum():
            continue
        shrunk = cv2.erode(part.astype(np.uint8), _disc(grown_px)).astype(bool) if grown_px else part
        if shrunk.any() and 1 / GROWTH <= shrunk.sum() / max(previous_area, 1) <= GROWTH:
            return shrunk
    return guess


def _carry(images, mask, frames, flows, step, motion, grown_px) -> list[np.ndarray]:
    """A silhouette carried frame by frame through `frames` (each `step` from the one before), warped by the
    flows back to it, `anchored`, refined -> the silhouettes of those frames."""
    out = []
    for k in frames:
        guess = warp(mask, flows[k]) if flows[k] is not None else mask
        m = motion[k] if motion is not None else None
        mask = refine(images[k], anchored(guess, int(mask.sum()), m, grown_px), m, flows[k])
        out.append(mask)
    return out


def propagate(images: list[np.ndarray], anchors: dict[int, np.ndarray], to_previous: list[np.ndarray | None],
              to_next: list[np.ndarray | None], motion: list[np.ndarray] | None = None, grown_px: int = 0
              ) -> np.ndarray:
    """Silhouettes known in some frames (anchors {frame: [H, W] bool}) carried to every other frame from the
    nearer anchor before or after it (a chain of GrabCuts drifts, so chains are kept short) -> [N, H, W] bool.
    images [N] [H, W, 3]; to_previous[k] / to_next[k]: frame k's flow [H, W, 2] to frame k - 1 / k + 1 (None at
    the ends); motion: the frames' motion masks (grown by `grown_px`), each an `anchored` guess and a vote."""
    N = len(images)
    out = np.zeros((N, *next(iter(anchors.values())).shape), bool)
    keys = sorted(anchors)
    for k in keys:
        out[k] = anchors[k]
    bounds = [-1, *keys, N]
    for left, right in zip(bounds, bounds[1:]):
        gap = list(range(left + 1, right))
        if not gap:
            continue
        # the gap's first half from the anchor on its left, the rest from the one on its right
        half = len(gap) // 2 + len(gap) % 2 if left >= 0 and right < N else (len(gap) if left >= 0 else 0)
        if left >= 0:
            for k, m in zip(gap[:half], _carry(images, out[left], gap[:half], to_previous, -1, motion, grown_px)):
                out[k] = m
        if right < N:
            back = gap[half:][::-1]
            for k, m in zip(back, _carry(images, out[right], back, to_next, 1, motion, grown_px)):
                out[k] = m
    return out


def level_with(flow: np.ndarray, p: np.ndarray) -> np.ndarray | None:
    """The surface at the fixation point's depth around its projection p (u, v): the connected pixels whose flow
    [H, W, 2] lies within ZERO_PARALLAX of the frame's median parallax (or FLOW_APART_PX) of the flow at p (a
    capture circling a point keeps it still in its frames; what lies nearer or further sweeps by) -> [H, W] bool
    with holes filled, or None where it touches the frame's border or covers more than MAX_SEED of it (a floor,
    not a subject)."""
    H, W = flow.shape[:2]
    x, y = int(np.floor(p[0])), int(np.floor(p[1]))
    if not (1 <= x < W - 1 and 1 <= y < H - 1):
        return None
    f = flow.astype(np.float32)
    dev = np.linalg.norm(f - np.median(f[y - 1:y + 2, x - 1:x + 2].reshape(-1, 2), axis=0), axis=-1)
    level = dev <= max(FLOW_APART_PX, ZERO_PARALLAX * float(np.median(dev)))
    n, labels = cv2.connectedComponents(level.astype(np.uint8), connectivity=4)
    region = labels == labels[y, x]
    if region[[0, -1], :].any() or region[:, [0, -1]].any() or region.mean() > MAX_SEED:
        return None
    return fill_holes(region)


def _seed_at_fixation(images, motion, uv, flows) -> dict[int, np.ndarray]:
    """Where to start: in each frame the surface `level_with` the fixation point's projection uv [N] ((u, v) or
    None), else the motion-mask component (holes filled) holding it, refined by GrabCut; the frame whose
    candidate GrabCut changes least (IoU) -> {that frame: GrabCut's silhouette}, or {} where no frame has one.
    One seed: in more frames on their own the candidates were right in too few (1-3 of 36 on the studio set)."""
    best = None
    for k, (m, p, flow) in enumerate(zip(motion, uv, flows)):
        if p is None or flow is None:
            continue
        x, y = int(np.floor(p[0])), int(np.floor(p[1]))
        if not (0 <= x < m.shape[1] and 0 <= y < m.shape[0]):
            continue
        region = level_with(flow, p)
        if region is None or region.sum() < MIN_PX:
            hit = [c for c in components(fill_holes(m), MIN_PX) if c[y, x]]
            region = hit[0] if hit else None
        if region is None:
            continue
        refined = refine(images[k], region, flow=flow, guard=False)
        agree = iou(refined, region)
        if best is None or agree > best[0]:
            best = (agree, k, refined)
    return {} if best is None else {best[1]: best[2]}


def holds(mask: np.ndarray, p: np.ndarray | None) -> bool:
    """Whether pixel p (u, v) lies in mask [H, W] grown by a third of its size."""
    if p is None or not mask.any():
        return False
    x, y = int(np.floor(p[0])), int(np.floor(p[1]))
    if not (0 <= x < mask.shape[1] and 0 <= y < mask.shape[0]):
        return False
    return bool(cv2.dilate(mask.astype(np.uint8), _disc(np.sqrt(mask.sum()) / 3))[y, x])


def segment(images: list[np.ndarray], c2w: np.ndarray, intrinsics: list[Intrinsics], motion: list[np.ndarray],
            to_previous: list[np.ndarray | None], to_next: list[np.ndarray | None],
            box: tuple[int, tuple[int, int, int, int]] | None = None, grown_px: int = 0
            ) -> tuple[np.ndarray | None, dict]:
    """The subject's silhouettes [N, H, W] bool (None: no subject found) and what found them (for report.json):
    images [N] [H, W, 3], c2w [N, 4, 4], motion [N] [H, W] bool (prepare's motion masks), the flows as
    `propagate` takes them; box: (frame, (x0, y0, x1, y1) pixels), the studio's; grown_px: how far prepare grew
    the motion masks."""
    fix = fixation(c2w)
    uv = [project(fix.point, c, i) if fix else None for c, i in zip(c2w, intrinsics)]
    report = {"seed": "none", "fixation": None if fix is None else {
        "point": [round(float(v), 4) for v in fix.point], "sweep_deg": round(fix.sweep_deg, 2),
        "rms": round(fix.rms, 4)}}
    flows = [p if p is not None else n for p, n in zip(to_previous, to_next)]  # each frame's to a neighbour
    if box is not None:
        f = box[0]
        seed, by = box_seed(images[f], box[1], motion[f], flows[f])
        anchors = {f: seed}
        report.update(seed="box", seed_frame=f, box_by=by)
        if not anchors[f].any():
            report.update(seed="none", why_none=f"the box on frame {f} holds nothing that stands apart from what is "
                          "around it or moves: draw it closer around the subject")
            return None, report
    elif fix is not None and fix.sweep_deg >= MIN_SWEEP_DEG and (anchors := _seed_at_fixation(
            images, motion, uv, flows)):
        report.update(seed="fixation", seed_frame=min(anchors))
    else:
        report["why_none"] = ("the cameras do not aim at one point" if fix is None or fix.sweep_deg < MIN_SWEEP_DEG
                              else "nothing moves where the cameras aim")
        return None, report
    masks = propagate(images, anchors, to_previous, to_next, motion, grown_px)
    on = float(np.mean([holds(m, p) for m, p in zip(masks, uv)])) if fix else 0.0
    report.update(on_fixation=round(on, 3), subject_fraction=round(float(masks.mean()), 4))
    if report["seed"] == "fixation" and on < ON_FIXATION:
        report.update(seed="none", why_none=f"what moves where the cameras aim leaves that point in {1 - on:.0%} "
                      "of the frames: a mover crossing it, not the subject they circle")
        return None, report
    return masks, report


def sheet(images: list[np.ndarray], masks: np.ndarray, count: int = 6, columns: int = 3) -> np.ndarray:
    """What was taken as the subject, for a studio to check before training: `count` frames spread over the clip
    (images [N] [H, W, 3] uint8), the silhouettes masks [N, H, W] tinted and outlined -> one RGB uint8 image,
    `columns` frames a row."""
    picks = np.linspace(0, len(images) - 1, min(count, len(images))).round().astype(int)
    tiles = []
    for k in picks:
        tile = to_uint8(images[k]).copy()
        m = masks[k]
        tile[m] = (0.55 * tile[m] + 0.45 * np.array([255, 64, 200])).astype(np.uint8)
        outline, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(tile, outline, -1, (255, 0, 255), 1)
        tiles.append(tile)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + columns], 1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, 0)
