"""Monocular depth models from a local model store: what `prepare` pins the subject's depth with.

The store is one folder (`BULLETTIME_MODELS`, default `$XDG_CACHE_HOME/bullettime/models` or
`~/.cache/bullettime/models`) holding models as they are published:
    NAME/                  a Hugging Face model folder (config.json + model.safetensors + preprocessor_config.json)
                           of a depth estimator transformers knows (Depth Anything V2, DPT), loaded from the folder
                           only: never a download at run time
    NAME.pt                a TorchScript file (input [1, 3, H, W] RGB in [0, 1], output relative inverse depth
                           [1, 1, h, w] or [1, h, w], MiDaS-style)
Every model gives a disparity map up to an unknown scale and shift; `depth.monocular_depth` aligns it per frame to
the frame's static 3D points. `CATALOGUE` names the models this project knows, best first, with the command that
adds one and its licence; `best_installed` is what prepare takes when none is named.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nsff_core.prepare.errors import PrepareError

MODELS_ENV = "BULLETTIME_MODELS"
STAGE = "depth"
# transformers' model types of the depth estimators the loader runs (their folders' config.json `model_type`)
HF_DEPTH_TYPES = ("depth_anything", "dpt")


@dataclass(frozen=True)
class KnownModel:
    """A depth model this project knows: its name in the store, its Hugging Face repository and licence."""

    name: str
    repo: str
    licence: str
    commercial: bool  # whether its licence allows commercial use

    def command(self, store: Path) -> str:
        """What a user with internet runs to add it to the store (huggingface_hub's `hf` CLI)."""
        return f'hf download {self.repo} --local-dir "{store / self.name}"'


# best first: `best_installed` takes the first one present
CATALOGUE = (
    KnownModel("depth-anything-v2-large", "depth-anything/Depth-Anything-V2-Large-hf", "CC-BY-NC-4.0", False),
    KnownModel("depth-anything-v2-base", "depth-anything/Depth-Anything-V2-Base-hf", "CC-BY-NC-4.0", False),
    KnownModel("depth-anything-v2-small", "depth-anything/Depth-Anything-V2-Small-hf", "Apache-2.0", True),
)


def store_dir() -> Path:
    """The model store: $BULLETTIME_MODELS, else the per-user cache folder."""
    if os.environ.get(MODELS_ENV):
        return Path(os.environ[MODELS_ENV]).expanduser()
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "bullettime" / "models"


def _hf_type(folder: Path) -> str | None:
    """The transformers model type of a model folder (None: not one, or not readable)."""
    try:
        return json.loads((folder / "config.json").read_text()).get("model_type")
    except (OSError, ValueError):
        return None


@dataclass(frozen=True)
class Installed:
    name: str
    path: Path
    kind: str  # "huggingface" or "torchscript"


def installed(store: Path | None = None) -> list[Installed]:
    """The depth models in the store: Hugging Face folders of a known depth type and TorchScript files."""
    store = store or store_dir()
    if not store.is_dir():
        return []
    out = []
    for p in sorted(store.iterdir()):
        if p.is_dir() and _hf_type(p) in HF_DEPTH_TYPES:
            out.append(Installed(p.name, p, "huggingface"))
        elif p.is_file() and p.suffix == ".pt":
            out.append(Installed(p.stem, p, "torchscript"))
    return out


def best_installed(store: Path | None = None) -> Installed | None:
    """The catalogue's best model in the store, else any installed one (by name), else None."""
    found = installed(store)
    by_name = {m.name: m for m in found}
    for known in CATALOGUE:
        if known.name in by_name:
            return by_name[known.name]
    return found[0] if found else None


def resolve(choice: str, store: Path | None = None) -> Installed:
    """A model named by the user: a path (a model folder or a .pt file) or the name of one in the store."""
    store = store or store_dir()
    p = Path(choice).expanduser()
    if not p.exists():
        by_name = {m.name: m for m in installed(store)}
        if choice in by_name:
            return by_name[choice]
        known = {k.name: k for k in CATALOGUE}
        hint = (f"add it with `{known[choice].command(store)}` (licence {known[choice].licence})" if choice in known
                else "give a model folder or .pt file, or the name of one `bullettime models` lists")
        raise PrepareError(STAGE, "depth_model_missing", f"no depth model {choice!r} in {store} and no such path", hint)
    if p.is_dir():
        kind = _hf_type(p)
        if kind not in HF_DEPTH_TYPES:
            what = "has no config.json" if kind is None else f"holds a {kind!r} model, not a depth estimator"
            raise PrepareError(STAGE, "not_a_depth_model", f"{p} {what}",
                               f"give a Hugging Face depth model folder ({', '.join(HF_DEPTH_TYPES)}), e.g. "
                               f"`{CATALOGUE[-1].command(store)}`")
        return Installed(p.name, p, "huggingface")
    return Installed(p.stem, p, "torchscript")


class HuggingFaceDepth:
    """A transformers depth estimator from a local folder (local_files_only: never downloads): its image
    processor resizes and normalises the frame, the model predicts relative inverse depth (or metric depth, for
    the metric variants, turned into its inverse), resized back to the frame."""

    def __init__(self, folder: Path, device: str = "cpu"):
        import torch
        from transformers import AutoImageProcessor, AutoModelForDepthEstimation

        try:
            self._processor = AutoImageProcessor.from_pretrained(folder, local_files_only=True)
            self._model = AutoModelForDepthEstimation.from_pretrained(folder, local_files_only=True).to(device).eval()
        except (OSError, ValueError) as e:
            raise PrepareError(STAGE, "depth_model_unreadable", f"{folder} cannot be loaded as a depth model ({e})",
                               "download the model folder again (config.json, model.safetensors, "
                               "preprocessor_config.json)") from e
        self._metric = getattr(self._model.config, "depth_estimation_type", "relative") == "metric"
        self._torch, self._device = torch, device
        self.name = f"{self._model.config.model_type}:{folder.name}"

    def disparity(self, img: np.ndarray) -> np.ndarray:
        """RGB uint8 [H, W, 3] -> relative inverse depth [H, W] float32."""
        import cv2

        torch = self._torch
        inputs = self._processor(images=img, return_tensors="pt").to(self._device)
        with torch.no_grad():
            out = self._model(**inputs).predicted_depth  # [1, h, w]
        out = out[0].float().cpu().numpy()
        if self._metric:
            out = 1.0 / np.maximum(out, 1e-6)
        return cv2.resize(out, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)


def load(model: Installed, device: str = "cpu"):
    """The model's runner (`.name`, `.disparity(img)`)."""
    from nsff_core.prepare.depth import MonocularDepth

    return HuggingFaceDepth(model.path, device) if model.kind == "huggingface" else MonocularDepth(model.path, device)


def listing(store: Path | None = None) -> str:
    """What `bullettime models` prints: the store, what is installed, and how to add each model this project knows."""
    store = store or store_dir()
    found = installed(store)
    best = best_installed(store)
    lines = [f"model store: {store} (set {MODELS_ENV} to use another folder)"]
    if found:
        lines.append("installed depth models:")
        lines += [f"  {m.name:26s} {m.kind:12s} {m.path}{'   <- used by prepare by default' if m == best else ''}"
                  for m in found]
    else:
        lines.append("no depth model is installed: prepare uses the SfM points as its depth prior, which gives a "
                     "moving subject the depth of what is behind it; a depth model pins it")
    lines.append("depth models this project knows (best first), and the command that adds one:")
    for k in CATALOGUE:
        use = "commercial use allowed" if k.commercial else "NON-COMMERCIAL use only"
        lines.append(f"  {k.name:26s} licence {k.licence} ({use})\n      {k.command(store)}")
    lines.append("any other Hugging Face depth folder (" + ", ".join(HF_DEPTH_TYPES) + ") or TorchScript .pt file "
                 "in the store, or given with --depth-model PATH, works too")
    return "\n".join(lines)
