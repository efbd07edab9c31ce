"""Optical flow between frames and its forward-backward consistency mask.

Default: OpenCV DIS (classical, no weights). With `weights`, a TorchScript flow network (for example
RAFT exported with torch.jit.script/trace) loaded from a local file: it takes two images
[1, 3, H, W] float RGB in [0, 255] and returns flow [1, 2, H, W] in pixels (or a list of refinements,
the last one used), the convention of RAFT's reference implementations.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nsff_core.cameras import pixel_grid
from nsff_core.prepare.errors import PrepareError


def warp(field: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Sample `field` [H, W, C] at x + flow(x) (bilinear, border-clamped): [H, W, C]."""
    h, w = flow.shape[:2]
    grid = pixel_grid(w, h) - 0.5 + flow
    return cv2.remap(field.astype(np.float32), grid[..., 0].astype(np.float32), grid[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def consistency_mask(fwd: np.ndarray, bwd: np.ndarray) -> np.ndarray:
    """Forward-backward check of the design note: |f + b(x + f)| < 0.5 (|f| + |b(x + f)|) + 0.5, and x + f in view.

    fwd [H, W, 2] from frame i to j, bwd [H, W, 2] from j to i -> bool [H, W] valid for fwd.
    """
    h, w = fwd.shape[:2]
    b_at = warp(bwd, fwd)
    lhs = np.linalg.norm(fwd + b_at, axis=-1)
    rhs = 0.5 * (np.linalg.norm(fwd, axis=-1) + np.linalg.norm(b_at, axis=-1)) + 0.5
    target = pixel_grid(w, h) + fwd
    inside = (target[..., 0] >= 0) & (target[..., 0] <= w) & (target[..., 1] >= 0) & (target[..., 1] <= h)
    return (lhs < rhs) & inside


@dataclass
class FlowPair:
    """Flow between frames i and j = i + 1: fwd [H, W, 2] (i -> j), bwd (j -> i) and their validity masks."""

    fwd: np.ndarray
    bwd: np.ndarray
    fwd_valid: np.ndarray
    bwd_valid: np.ndarray


class FlowEstimator:
    """Two RGB uint8 images [H, W, 3] -> flow [H, W, 2] from the first to the second, in pixels."""

    name = "opencv-dis"

    def __init__(self):
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (a, b))
        return self._dis.calc(ga, gb, None).astype(np.float32)

    def pair(self, a: np.ndarray, b: np.ndarray, K_a: np.ndarray | None = None, K_b: np.ndarray | None = None
             ) -> FlowPair:
        """Flow both ways between a and b. Frames of different cameras (K_a, K_b [3, 3] differ, as in a rig
        of several cameras) are compared in one camera: each flow is measured from one image to the other
        resampled to its intrinsics, then mapped back. A change of intrinsics alone is an exact 2D affine
        map, and without it a zoom between the frames is motion that a flow method cannot follow."""
        if K_a is None or K_b is None or np.allclose(K_a, K_b):
            fwd, bwd = self(a, b), self(b, a)
        else:
            A = K_a @ np.linalg.inv(K_b)  # pixels of camera b -> the same rays in camera a
            fwd = _through(self(a, resample(b, A)), np.linalg.inv(A))
            bwd = _through(self(b, resample(a, np.linalg.inv(A))), A)
        return FlowPair(fwd, bwd, consistency_mask(fwd, bwd), consistency_mask(bwd, fwd))


def resample(img: np.ndarray, A: np.ndarray) -> np.ndarray:
    """`img` [H, W, C] seen through the affine pixel map A [3, 3] (pixel centres at col + 0.5): out(A x) = img(x);
    where no pixel of `img` lands stays black."""
    h, w = img.shape[:2]
    M = A[:2].copy()
    M[:, 2] += M[:, :2] @ [0.5, 0.5] - 0.5  # OpenCV puts pixel centres at integers
    return cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _through(flow: np.ndarray, A: np.ndarray) -> np.ndarray:
    """A flow [H, W, 2] whose matches x + f lie in a resampled image, with the matches mapped by A [3, 3]."""
    h, w = flow.shape[:2]
    x = pixel_grid(w, h)
    y = (x + flow) @ A[:2, :2].T + A[:2, 2]
    return (y - x).astype(np.float32)


class TorchScriptFlow(FlowEstimator):
    """A learned flow network from a local TorchScript file (see module docstring for its interface)."""

    def __init__(self, weights: str | Path, device: str | None = None):
        import torch  # only this path needs torch

        path = Path(weights)
        if not path.is_file():
            raise PrepareError("flow", "weights_missing", f"flow weights {path} do not exist",
                               "pass the path of a TorchScript flow model, or leave --flow-weights out for DIS")
        try:
            self._model = torch.jit.load(str(path), map_location=device or "cpu").eval()
        except Exception as e:
            raise PrepareError("flow", "weights_unreadable", f"{path.name} is not a TorchScript model ({e})",
                               "export the network with torch.jit.script or torch.jit.trace") from e
        self._torch, self._device = torch, device or "cpu"
        self.name = f"torchscript:{path.name}"

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        torch = self._torch
        ta, tb = (torch.from_numpy(x).permute(2, 0, 1)[None].float().to(self._device) for x in (a, b))
        with torch.no_grad():
            out = self._model(ta, tb)
        if isinstance(out, (list, tuple)):
            out = out[-1]
        flow = out[0].permute(1, 2, 0).cpu().numpy().astype(np.float32)
        if flow.shape != (*a.shape[:2], 2):
            raise PrepareError("flow", "weights_bad_output", f"the flow model returned shape {tuple(out.shape)}",
                               "the model must return [1, 2, H, W] for inputs [1, 3, H, W]")
        return flow


def make_estimator(weights: str | Path | None = None) -> FlowEstimator:
    return TorchScriptFlow(weights) if weights else FlowEstimator()


def end_point_error(flow: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean |flow - gt| over `mask` (all pixels when None)."""
    e = np.linalg.norm(flow - gt, axis=-1)
    return float(e[mask].mean() if mask is not None else e.mean())
