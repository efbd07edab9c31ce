"""The subjects' masks: prepare's motion masks cleaned into whole subjects and tracked over the frames.

A motion mask marks pixels whose flow no static point explains: it has holes where a subject's texture is flat
(its flow is ambiguous there), specks where the flow failed on the background, and pieces of a subject that a
frame lost. Per frame the holes are filled and the components too small to be a subject dropped; a component
is kept only when a neighbouring frame has one near it (a speck flickers, a subject persists), and components
are tracked frame to frame by their nearest centroids, so each subject keeps one id over the clip.
"""
from __future__ import annotations

import cv2
import numpy as np


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """[H, W] bool -> the mask with every region it encloses (not reachable from the image border) filled."""
    m = mask.astype(np.uint8)
    outside = np.pad(1 - m, 1, constant_values=1)
    flood = outside.copy()
    cv2.floodFill(flood, np.zeros((flood.shape[0] + 2, flood.shape[1] + 2), np.uint8), (0, 0), 2)
    return mask | (flood[1:-1, 1:-1] != 2)


def components(mask: np.ndarray, min_area: int) -> list[np.ndarray]:
    """The 8-connected components [H, W] bool of a mask with at least `min_area` pixels, largest first."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= min_area]
    keep.sort(key=lambda k: -stats[k, cv2.CC_STAT_AREA])
    return [labels == k for k in keep]


def _centre(part: np.ndarray) -> tuple[np.ndarray, float]:
    """A component's centroid (x, y) in pixels (centres at +0.5) and its size sqrt(area)."""
    ys, xs = np.nonzero(part)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5]), float(np.sqrt(len(xs)))


def subject_masks(masks: np.ndarray, min_fraction: float = 0.002, relative_area: float = 0.1,
                  reach: float = 1.5) -> np.ndarray:
    """Motion masks [N, H, W] bool -> subject labels [N, H, W] int16 (0: no subject; k > 0: subject k, the same
    k in every frame it is in). A frame's component is a subject's piece when it has at least `min_fraction` of
    the image and `relative_area` of that frame's largest component, and a component of frame n -+ 1 lies within
    `reach` times their sizes' sum of its centroid (else it is a speck of one frame). Ids follow the nearest
    centroid within that reach in the frame before; a component with none starts a new id."""
    N, H, W = masks.shape
    min_area = max(1, int(round(min_fraction * H * W)))
    parts = []
    for m in masks:
        comps = components(fill_holes(m.astype(bool)), min_area)
        if comps:
            largest = comps[0].sum()
            comps = [c for c in comps if c.sum() >= relative_area * largest]
        parts.append([(c, *_centre(c)) for c in comps])

    def near(a, b) -> bool:
        return float(np.linalg.norm(a[1] - b[1])) <= reach * (a[2] + b[2])

    labels = np.zeros((N, H, W), np.int16)
    previous, next_id = [], 1
    for n in range(N):
        kept = [p for p in parts[n] if any(near(p, q) for k in (n - 1, n + 1) if 0 <= k < N for q in parts[k])]
        current, taken = [], set()
        for p in kept:
            match = [(float(np.linalg.norm(p[1] - q[1])), k) for q, k in previous if near(p, q) and k not in taken]
            k = min(match)[1] if match else None
            if k is None:
                k, next_id = next_id, next_id + 1
            taken.add(k)
            labels[n][p[0]] = k
            current.append((p, k))
        previous = current
    return labels
