"""The deformable sparse kernel (DSK) of Deblur-NeRF, used by NSFF-RFCT while training (design note section 4).

A blurred pixel is modelled as the weighted sum of N sharp rays. Each training image has N canonical
kernel points and a 32-d embedding; a small MLP G_Phi deforms the points per pixel, shifts each ray's
origin a little and weights the rays. At inference the kernel is not used: pinhole rays give sharp images.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from nsff_core.config import KernelConfig
from nsff_core.encodings import encoded_size, positional_encoding

GAMMA = 2.2


@dataclass
class KernelRays:
    pixel_offsets: torch.Tensor  # [R, N, 2] pixels: where each kernel ray passes, relative to the pixel centre
    origin_offsets: torch.Tensor  # [R, N, 2] camera-frame x-y shift of each ray's origin (dO)
    weights: torch.Tensor  # [R, N] softmax over the N points
    point_offset_0: torch.Tensor  # [R, 2] q'_0 - p: the deformed point 0 relative to the pixel (for L_ali)
    origin_offset_0: torch.Tensor  # [R, 2] dO of point 0 (for L_ali)


class DeformableSparseKernel(nn.Module):
    """G_Phi: PE(kernel point, 2 freq) + PE(pixel, 2 freq) + image embedding -> (dO, dq, weight) per point."""

    def __init__(self, n_images: int, cfg: KernelConfig):
        super().__init__()
        self.cfg = cfg
        self.points = nn.Parameter(torch.randn(n_images, cfg.points, 2) * 0.1)
        self.embedding = nn.Parameter(torch.zeros(n_images, cfg.embed_dim))
        in_dim = encoded_size(2, 2) * 2 + cfg.embed_dim
        self.hidden = nn.ModuleList([nn.Linear(in_dim if i == 0 else cfg.width + (in_dim if i == cfg.depth - 1 else 0),
                                               cfg.width) for i in range(cfg.depth)])
        self.out = nn.Linear(cfg.width, 5)

    def forward(self, image: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> KernelRays:
        """image: [R] training image indices; uv: [R, 2] pixel coords of the ray centres."""
        R, N = uv.shape[0], self.cfg.points
        canon = torch.tanh(self.points[image]) * self.cfg.max_offset_px  # [R, N, 2]
        scale = uv.new_tensor([width, height])
        pix = (uv / scale) * 2 - 1  # normalised so the encoding sees [-1, 1]
        x = torch.cat([positional_encoding(canon / self.cfg.max_offset_px, 2),
                       positional_encoding(pix, 2)[:, None].expand(R, N, -1),
                       self.embedding[image][:, None].expand(R, N, -1)], -1)
        h = x
        for i, layer in enumerate(self.hidden):
            if i == self.cfg.depth - 1:
                h = torch.cat([h, x], -1)  # the input again before the last hidden layer (Deblur-NeRF)
            h = torch.relu(layer(h))
        o = self.out(h)
        d_origin = o[..., 0:2] * 0.01  # "output scale reduced 100 times"
        pixel = canon + o[..., 2:4]
        weights = torch.softmax(o[..., 4], -1)
        return KernelRays(pixel, d_origin, weights, pixel[:, 0], d_origin[:, 0])


def blur_composite(colors: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The blurred pixel: sum_q w_q c_q in linear light, tone-mapped back with gamma 1/2.2.

    colors: [R, N, 3] sRGB-like renders of the kernel rays in [0, 1]; weights: [R, N] summing to 1 -> [R, 3].
    """
    linear = colors.clamp_min(1e-6) ** GAMMA
    return (weights[..., None] * linear).sum(-2).clamp_min(1e-8) ** (1.0 / GAMMA)
