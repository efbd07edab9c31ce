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


# a training run's steps on one bar (`phased`): their shares of its time on a CPU (the scene's textures, frozen
# moments and scores follow the training itself)
TRAIN_PHASES = {"train": (0.0, 0.85), "sources": (0.85, 0.92), "moment": (0.92, 0.95), "eval": (0.95, 1.0)}


def phased(progress: Progress, phases: dict[str, tuple[float, float]]) -> Progress:
    """`progress` with each step's own fraction placed in its share of the whole ({step: (start, end)}; a step
    not named keeps its fraction), never going down: one bar over all the steps."""
    shown = [0.0]

    def report(stage: str, fraction: float, message: str) -> None:
        a, b = phases.get(stage, (0.0, 1.0))
        shown[0] = max(shown[0], a + (b - a) * min(max(fraction, 0.0), 1.0))
        progress(stage, shown[0], message)

    return report
