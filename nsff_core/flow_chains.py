"""Optical flow chained over several frames: where pixels of frame i land in frame i +- k (k = 2..K).

The measured flows go to the next and the previous frame only; chaining them (the flow of frame i+1 read at
where frame i's pixel landed, and so on) gives each pixel a track over K frames for the multi-frame L_geo.
Only a batch's rays are chained, when the batch is drawn: no per-frame copy of K flow fields in memory.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def chain_flows(flow: torch.Tensor, valid: torch.Tensor, frame: int, uv: torch.Tensor, step: int, frames: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """flow: [N, H, W, 2] each frame's flow to frame i + step (pixels; step = 1 forward, -1 backward);
    valid: [N, H, W] bool, its consistency mask; uv: [R, 2] pixel centres (col + 0.5, row + 0.5) of `frame`;
    frames: K >= 2.

    Returns (chain [K-1, R, 2], chain_valid [K-1, R] bool): chain[k-2] is the displacement from `frame` to frame
    `frame` + step * k, the flows summed along the track (each further flow read bilinearly where the track has got
    to). A track is valid while every flow on it is valid (read at the nearest pixel), it stays inside the image and
    the frame it reaches exists.
    """
    N, H, W = flow.shape[:3]
    size = torch.tensor([W, H], dtype=flow.dtype, device=flow.device)

    def read(image: torch.Tensor, pos: torch.Tensor, mode: str) -> torch.Tensor:  # [C, H, W] at [R, 2] -> [R, C]
        grid = (pos / size * 2 - 1)[None, :, None]  # grid_sample's [-1, 1], align_corners=False: pixel edges at +-1
        return F.grid_sample(image[None], grid, mode=mode, padding_mode="border", align_corners=False)[0, :, :, 0].T

    inside = lambda p: ((p >= 0) & (p < size)).all(-1)  # noqa: E731
    px = uv.long()
    disp = flow[frame, px[:, 1], px[:, 0]]
    ok = valid[frame, px[:, 1], px[:, 0]] & (0 <= frame + step < N)
    chains, oks = [], []
    for k in range(2, frames + 1):
        m = frame + step * (k - 1)  # the frame the track has reached, whose flow it follows next
        if not 0 <= m + step < N:
            chains.append(torch.zeros_like(disp))
            oks.append(torch.zeros_like(ok))
            continue
        pos = uv + disp
        ok = ok & inside(pos) & (read(valid[m].to(flow.dtype)[None], pos, "nearest")[:, 0] > 0.5)
        disp = disp + read(flow[m].permute(2, 0, 1), pos, "bilinear")
        ok = ok & inside(uv + disp)
        chains.append(disp)
        oks.append(ok)
    return torch.stack(chains), torch.stack(oks)
