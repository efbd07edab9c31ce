"""Mask operations the subject's silhouettes are made with (`subject.segment`): holes filled, components."""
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
