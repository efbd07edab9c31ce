"""Input encodings for the fields."""
from __future__ import annotations

import torch


def positional_encoding(x: torch.Tensor, n_freqs: int, include_input: bool = True) -> torch.Tensor:
    """NeRF's frequency encoding: x [..., C] -> [..., C (include_input + 2 n_freqs)].

    Channels: x, then sin(2^k x) and cos(2^k x) for k = 0 .. n_freqs-1 (frequencies 2^k, not 2^k pi, as in
    the official NeRF / NSFF code).
    """
    parts = [x] if include_input else []
    for k in range(n_freqs):
        parts += [torch.sin(x * 2.0 ** k), torch.cos(x * 2.0 ** k)]
    return torch.cat(parts, -1)


def encoded_size(channels: int, n_freqs: int, include_input: bool = True) -> int:
    """Width of `positional_encoding` for `channels` inputs."""
    return channels * (int(include_input) + 2 * n_freqs)
