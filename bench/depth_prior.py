"""What a learned depth prior gives (issue 35), measured with a simulated one on the synthetic capture:

    .venv/bin/python bench/depth_prior.py models            # write bench/out/depth_models/{simulated,true}.pt
    .venv/bin/python bench/depth_prior.py scenes            # prepare the sharp capture with each as --depth-model
    .venv/bin/python bench/depth_prior.py train --prior simulated --seed 0 [--steps 3000]
    .venv/bin/python bench/depth_prior.py accuracy          # each prior's depth error, static pixels and movers'
    then bench/textured.py eval on the runs (field-only and textured, held-out views and the frozen orbit)

No depth network's weights can be downloaded here, so the prior is *simulated*: the generator's true depth,
degraded as monocular networks err, inside a TorchScript file that goes through the same model store path as a
real model (`depth_models.resolve` -> `MonocularDepth` -> `monocular_depth`'s per-frame robust alignment):
- per frame an unknown scale (0.5 to 2) and shift (-0.2 to 0.2 of its median) of the disparity;
- edges blurred (a 3 px Gaussian, sigma 1.5) and about 10% multiplicative noise, smooth over ~8 px;
- frame-to-frame flicker: a smooth gain field of +-5% that changes every frame.
The file holds the capture's frames (as 32x18 thumbnails) and their maps; given an image it returns the map of
the frame it matches. `true.pt` returns the exact disparity (the ceiling). Every figure made with it is a
simulated prior's, never a real network's.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import OUT, SYNTHETIC_RUN, synthetic_scenes  # noqa: E402

MODELS = OUT / "depth_models"
THUMB = (32, 18)  # the size the lookup compares images at


def degraded(disparity: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A monocular network's kind of errors on a true disparity map [H, W] (module docstring)."""
    import cv2

    d = cv2.GaussianBlur(disparity.astype(np.float32), (0, 0), 1.5)
    h, w = d.shape

    def smooth_field(std: float, cell: int) -> np.ndarray:
        small = rng.normal(0, std, (max(h // cell, 2), max(w // cell, 2))).astype(np.float32)
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    d = d * (1 + smooth_field(0.10, 8)) * (1 + smooth_field(0.05, 48))
    scale, shift = np.exp(rng.uniform(np.log(0.5), np.log(2.0))), rng.uniform(-0.2, 0.2) * float(np.median(d))
    return (scale * d + shift).astype(np.float32)


def write_models() -> dict[str, Path]:
    """simulated.pt and true.pt for the synthetic capture's training frames."""
    import cv2

    from nsff_core.images import read_rgb

    capture = synthetic_scenes()["capture"]
    names = sorted(p.stem for p in (capture / "train" / "images").glob("*.png"))
    thumbs = np.stack([cv2.resize(read_rgb(capture / "train" / "images" / f"{n}.png"), THUMB,
                                  interpolation=cv2.INTER_AREA) for n in names]).astype(np.float32) / 255
    true = np.stack([1.0 / np.load(capture / "train" / "gt" / f"{n}.npz")["depth"] for n in names])
    rng = np.random.default_rng(0)
    maps = {"true": true, "simulated": np.stack([degraded(d, rng) for d in true])}
    MODELS.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, m in maps.items():
        module = torch.jit.script(FrameLookup(torch.from_numpy(thumbs).permute(0, 3, 1, 2), torch.from_numpy(m)))
        module.save(str(MODELS / f"{name}.pt"))
        out[name] = MODELS / f"{name}.pt"
    return out


class FrameLookup(nn.Module):
    """[1, 3, H, W] RGB in [0, 1] -> [1, 1, H', W'] the stored disparity of the frame it matches best."""

    def __init__(self, thumbs: torch.Tensor, maps: torch.Tensor):
        super().__init__()
        self.register_buffer("thumbs", thumbs)  # [N, 3, h, w]
        self.register_buffer("maps", maps)  # [N, H', W']

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        small = nn.functional.interpolate(x, size=(self.thumbs.shape[2], self.thumbs.shape[3]), mode="area")
        k = int(torch.argmin((self.thumbs - small).abs().mean(dim=(1, 2, 3))))
        return self.maps[k][None, None]


def prior_scenes(models: dict[str, Path]) -> dict[str, Path]:
    """The sharp capture prepared with each simulated model as its depth model."""
    from nsff_core.prepare.options import FrameSelection
    from nsff_core.prepare.pipeline import PrepareOptions, prepare

    capture = synthetic_scenes()["capture"]
    out = {}
    for name, path in models.items():
        scene = OUT / f"{capture.name}_scene_sharp_prior_{name}"
        if not (scene / "transforms.json").exists():
            prepare(capture / "train", scene, PrepareOptions(selection=FrameSelection(height=None, target_frames=None),
                                                             depth_model=str(path), force=True))
        out[name] = scene
    return out


def accuracy(scene: Path) -> dict:
    """Median relative depth error of a prepared scene's depth prior against the generator's true depth, on the
    static pixels and on the movers' (the generator's exact masks), and the share of movers' pixels with a prior."""
    from nsff_core.files import read_json

    capture = synthetic_scenes()["capture"]
    static, movers, covered = [], [], []
    for f in read_json(scene / "transforms.json")["frames"]:
        gt = np.load(capture / "train" / "gt" / f"{f['frame_index']:05d}.npz")
        prior, true, dyn = np.load(scene / f["depth_file_path"]), gt["depth"], gt["dynamic"].astype(bool)
        err = np.abs(prior - true) / true
        static.append(err[~dyn & np.isfinite(err)])
        movers.append(err[dyn & np.isfinite(err)])
        covered.append(np.isfinite(prior[dyn]).mean() if dyn.any() else 1.0)
    med = lambda parts: round(float(np.median(np.concatenate(parts))), 4) if sum(map(len, parts)) else None  # noqa: E731
    return {"scene": scene.name, "static_rel_err": med(static), "movers_rel_err": med(movers),
            "movers_with_prior": round(float(np.mean(covered)), 3)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("models")
    sub.add_parser("scenes")
    sub.add_parser("accuracy", help="each prior's median relative depth error, static pixels and movers'")
    t = sub.add_parser("train")
    t.add_argument("--prior", choices=("simulated", "true"), required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--set", action="append", default=[])
    t.add_argument("--tag", default="", help="added to the run's folder name (a variant's runs apart)")
    a = p.parse_args()
    if a.cmd == "models":
        for name, path in write_models().items():
            print(name, path)
    elif a.cmd == "scenes":
        for name, scene in prior_scenes({n: MODELS / f"{n}.pt" for n in ("simulated", "true")}).items():
            print(name, scene)
    elif a.cmd == "accuracy":
        for scene in (synthetic_scenes()["sharp"], *prior_scenes({n: MODELS / f"{n}.pt" for n in ("simulated", "true")}).values()):
            print(json.dumps(accuracy(scene)))
    else:
        from nsff_core.config import apply_overrides, preset
        from nsff_core.trainer import Trainer

        torch.set_num_threads(1)
        scene = prior_scenes({a.prior: MODELS / f"{a.prior}.pt"})[a.prior]
        cfg = apply_overrides(preset("rfct-fast"), [*SYNTHETIC_RUN, "train.preview_every=1000000000",
                                                    f"train.seed={a.seed}", *a.set])
        run = OUT / "subject" / f"rfct-fast_prior_{a.prior}{a.tag and '_' + a.tag}_s{a.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
        result = Trainer(scene, run, cfg).train(steps=a.steps)
        print(f"{run}: {result.step} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
