"""The relative depth within a subject's silhouette, without a depth model: a bulge toward the camera.

A sphere of radius R seen at depth D as a disc of radius rho pixels (rho = f R / D) lies, at rho' pixels from
the disc's centre, R sqrt(1 - (rho' / rho)^2) in front of the plane through its centre. For any silhouette the
distance to its outline d (the distance transform) plays rho - rho', its largest value rho: the offset is
R sqrt(1 - (1 - d / rho)^2) with R = rho D / f, the silhouette's own size at its depth.
"""
from __future__ import annotations

import cv2
import numpy as np


def bulge(mask: np.ndarray, depth: float, focal: float) -> np.ndarray:
    """How far in front of the silhouette's plane each of its pixels lies: mask [H, W] bool, the subject's depth
    (view axis, any unit), the focal length (pixels) -> offsets [H, W] in depth's unit (0 outside the mask)."""
    m = mask.astype(np.uint8)
    if not m.any():
        return np.zeros(mask.shape, np.float32)
    # a pixel's centre lies half a pixel inside the edge of a one-pixel-wide rim: the outline passes at the
    # pixels' edges, not through the outer pixels' centres
    d = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1] - 0.5
    d = np.clip(d, 0.0, None)
    rho = float(d.max()) + 0.5  # the inscribed radius, to the outline
    radius = rho * depth / focal
    u = np.clip(1.0 - (d + 0.5) / rho, 0.0, 1.0)
    return np.where(mask, radius * np.sqrt(1.0 - u * u), 0.0).astype(np.float32)
