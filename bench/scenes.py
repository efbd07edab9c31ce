"""The benchmark scenes: one synthetic capture (cached under bench/out/) prepared from its known poses,
sharp and motion-blurred. Shared by the bench scripts."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def synthetic_scenes(width: int = 256, height: int = 144, frames: int = 36) -> dict[str, Path]:
    """{"capture": the synthetic capture, "sharp": its scene, "blur": the motion-blurred scene}."""
    from nsff_core.prepare.frames import FrameSelection
    from nsff_core.prepare.pipeline import PrepareOptions, prepare
    from nsff_core.synthetic import SyntheticConfig, generate

    cap = OUT / f"synthetic_{width}x{height}_{frames}"
    if not (cap / "meta.json").exists():
        generate(cap, SyntheticConfig(width=width, height=height, frames=frames))
    scenes = {"capture": cap}
    for name, src in (("sharp", "train"), ("blur", "train_blur")):
        scene = OUT / f"{cap.name}_scene_{name}"
        if not (scene / "transforms.json").exists():
            prepare(cap / src, scene, PrepareOptions(selection=FrameSelection(height=None), force=True))
        scenes[name] = scene
    return scenes
