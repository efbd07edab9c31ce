"""Which pixels of a run's source frames make their meshes, and how many frames a view draws and colours from:
what the rasterised render (`baked_render`) draws and the page's live player (`live_scene`) is sent, one rule
for both."""
from __future__ import annotations

import torch

from nsff_core.images import grow_mask

MESHES = 4  # source frames whose static meshes a view is drawn from: the nearest in viewing direction
EDGE_STEP = 0.1  # a depth step of this share between neighbouring pixels splits a frame's mesh
# the sources a static surface point's colour may come from: the nearest 4, where the ray-marched render looks
# among 8 (on the studio set 4 were 0.04 dB nearer the truth held out, 0.3 in the orbit, and 1.5x faster)
CANDIDATES = 4


def static_pixels(depth: torch.Tensor, moving: torch.Tensor, dilate_px: int) -> torch.Tensor:
    """A frame's pixels its static mesh is made of: depth [H, W] known (> 0) and outside its motion mask moving
    [H, W] (bool) grown by dilate_px -> [H, W] bool."""
    grown = torch.from_numpy(grow_mask(moving.cpu().numpy(), dilate_px)).to(depth.device)
    return ~grown & torch.isfinite(depth) & (depth > 0)


def moving_pixels(depth: torch.Tensor, moving: torch.Tensor, subject: torch.Tensor) -> torch.Tensor:
    """A frame's pixels its moving mesh is made of: inside its motion mask moving [H, W] (bool), at a known depth,
    off its subject [H, W] (bool: the subject layer draws those at its placed depth; at the fields' depth they lie
    on the wall behind) -> [H, W] bool."""
    return moving & ~subject & torch.isfinite(depth) & (depth > 0)
