"""Procedural bullet-time captures with exact ground truth (tests, benchmarks, the demo)."""
from nsff_core.synthetic.config import STUDIO, SyntheticConfig

__all__ = ["STUDIO", "SyntheticConfig", "generate"]


def __getattr__(name: str):
    # `generate` (capture.py: OpenCV, ffmpeg) is imported when first asked for: the config alone stays light
    if name == "generate":
        from nsff_core.synthetic.capture import generate

        return generate
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
