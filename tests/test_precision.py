"""train.amp: bf16 autocast only where the device does bf16 in hardware ("auto"), or as asked."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from nsff_core.config import Config, apply_overrides, preset
from nsff_core.precision import native_bf16, use_bf16

CPU = torch.device("cpu")


def _cpuinfo_flags() -> set[str]:
    p = Path("/proc/cpuinfo")
    if not p.is_file():
        pytest.skip("no /proc/cpuinfo to read the CPU's flags from (not Linux)")
    return {f for line in p.read_text().splitlines() if line.startswith("flags") for f in line.split(":")[1].split()}


def test_auto_follows_the_cpus_bf16_instructions():
    flags = _cpuinfo_flags()
    hardware = bool({"amx_bf16", "avx512_bf16"} & flags)
    assert native_bf16(CPU) is hardware
    assert use_bf16("auto", CPU) is hardware
    assert use_bf16("bf16", CPU) is True and use_bf16("off", CPU) is False
    assert native_bf16(torch.device("meta")) is False


def test_a_mode_outside_the_choices_is_named():
    with pytest.raises(ValueError, match="auto, bf16, off"):
        use_bf16("fp16", CPU)
    with pytest.raises(ValueError, match="train.amp='true': choose one of auto, bf16, off"):
        apply_overrides(preset("rfct-cpu"), ["train.amp=true"])
    assert apply_overrides(preset("rfct-cpu"), ["train.amp=off"]).train.amp == "off"


def test_configs_saved_with_a_boolean_amp_still_read():
    """Before modes, amp was a bool, and true was the CPU presets' speed choice: it reads as "auto"."""
    d = preset("rfct-cpu").to_json()
    assert d["train"]["amp"] == "auto"
    for old, new in ((True, "auto"), (False, "off")):
        d["train"]["amp"] = old
        assert Config.from_json(d).train.amp == new
