"""Procedural bullet-time captures with exact ground truth (tests, benchmarks, the demo)."""
from nsff_core.synthetic.generate import SyntheticConfig, generate

__all__ = ["SyntheticConfig", "generate"]
