"""Progress reporting shared by long stages: a callback (stage, fraction in [0, 1], message)."""
from __future__ import annotations

from typing import Callable, Protocol


class Progress(Protocol):
    def __call__(self, stage: str, fraction: float, message: str) -> None: ...


def silent(stage: str, fraction: float, message: str) -> None:
    pass


def sub(progress: Progress, stage: str, lo: float, hi: float) -> Callable[[float, str], None]:
    """A (fraction, message) reporter for one stage, mapping its own [0, 1] onto [lo, hi] of the run."""
    return lambda frac, msg="": progress(stage, lo + (hi - lo) * min(max(frac, 0.0), 1.0), msg)
