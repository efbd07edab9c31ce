"""The float type the fields compute in (`train.amp`): bf16 autocast is a speed choice, taken only where the
device does bf16 matmuls in hardware. Where it does not, bf16 is emulated and slower than float32: on the
project's AVX2 CPUs a tiny rfct-cpu step took 1.7-4.4 s in bf16 against 0.13-0.46 s in float32 (the 5x96 MLPs'
matmuls 20x slower; stop 51, docs/speed.md), where the AMX CPU the CPU presets were tuned on gained 1.7x."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import torch

from nsff_core.config import checked_choice

# the CPU flags (Linux /proc/cpuinfo) of a bf16 matmul in hardware: AMX tiles or AVX-512's BF16 instructions
_CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@lru_cache(maxsize=None)
def _cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: no flags read, so no bf16 assumed
        return frozenset()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return frozenset(line.partition(":")[2].split())


def native_bf16(device: torch.device) -> bool:
    """Whether `device` computes bf16 matmuls in hardware (a CUDA GPU that supports bf16; a CPU with AMX or
    AVX-512 BF16)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return any(f in _cpu_flags() for f in _CPU_BF16_FLAGS)
    return False


def use_bf16(mode: str, device: torch.device) -> bool:
    """Whether the fields autocast to bf16 for `train.amp` = mode on `device`: "bf16" always, "off" never,
    "auto" where the device does bf16 in hardware (`native_bf16`)."""
    if checked_choice("train.amp", mode) == "auto":
        return native_bf16(device)
    return mode == "bf16"
