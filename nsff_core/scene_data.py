"""A prepared scene (see `prepare.pipeline`) as tensors for training, and batches of rays from it."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nsff_core.cameras import Intrinsics, view_camera
from nsff_core.files import read_json
from nsff_core.flow_chains import chain_flows
from nsff_core.images import read_mask, read_rgb
from nsff_core.prepare.bounds import normalize_poses
from nsff_core.rays import NDC


class SceneError(ValueError):
    """A scene folder that cannot be trained on; the message says what is missing and what to do."""


@dataclass
class SceneMeta:
    """What rendering needs from a scene, without its images: saved in every checkpoint."""

    frame_intrinsics: list[Intrinsics]  # [N] each frame's own camera (all the same for one camera)
    c2w: np.ndarray  # [N, 4, 4] normalised OpenGL camera-to-world
    times: np.ndarray  # [N] in [0, 1], increasing
    normalization: dict  # {"average_pose": 4x4, "scale": s}: world of transforms.json -> normalised
    ndc: NDC
    names: list[str]

    @property
    def intrinsics(self) -> Intrinsics:
        """The camera new views are rendered with (`cameras.view_camera` of the frames')."""
        return view_camera(self.frame_intrinsics)

    def to_json(self) -> dict:
        return {"frame_intrinsics": [i.as_dict() for i in self.frame_intrinsics], "c2w": self.c2w.tolist(),
                "times": self.times.tolist(), "normalization": self.normalization, "ndc": self.ndc.as_dict(),
                "names": self.names}

    @staticmethod
    def from_json(d: dict) -> "SceneMeta":
        # checkpoints from before per-frame cameras hold the one camera every frame had
        cams = ([Intrinsics(**i) for i in d["frame_intrinsics"]] if "frame_intrinsics" in d
                else [Intrinsics(**d["intrinsics"])] * len(d["c2w"]))
        return SceneMeta(cams, np.asarray(d["c2w"]), np.asarray(d["times"]), d["normalization"], NDC(**d["ndc"]),
                         list(d["names"]))

    def normalize(self, c2w_world: np.ndarray) -> np.ndarray:
        """Cameras [..., 4, 4] in the frame of transforms.json -> the normalised training frame."""
        c2w = np.asarray(c2w_world, dtype=np.float64).reshape(-1, 4, 4)
        return normalize_poses(c2w, self.normalization).reshape(np.shape(c2w_world))

    def world_cameras(self) -> np.ndarray:
        """The training cameras [N, 4, 4] back in the frame of transforms.json (inverse of `normalize`)."""
        c2w = self.c2w.copy()
        c2w[:, :3, 3] /= self.normalization["scale"]
        return np.asarray(self.normalization["average_pose"]) @ c2w

    @staticmethod
    def field_time(time) -> float:
        """Scene time in [0, 1] -> the dynamic field's input in [-1, 1]."""
        return 2.0 * time - 1.0


@dataclass
class Batch:
    """R rays from one frame i; neighbour axis J = 2 is (i-1, i+1)."""

    frame: int
    uv: torch.Tensor  # [R, 2] pixel centres
    rgb: torch.Tensor  # [R, 3] observed colour
    flow: torch.Tensor  # [2, R, 2] measured optical flow to i-1 and i+1, pixels
    flow_valid: torch.Tensor  # [2, R] consistent flow (0 where the neighbour does not exist)
    neighbour_valid: torch.Tensor  # [2] 1 where frame i-1 / i+1 exists
    disparity: torch.Tensor  # [R] depth prior as 1 / depth
    disparity_valid: torch.Tensor  # [R] bool
    moving: torch.Tensor  # [R] bool, in the frame's motion mask
    # the flows chained to i -+ k, k = 2..K (`SceneData(chain_frames=K)`; None without): pixels, and their validity
    chain_flow: torch.Tensor | None = None  # [2, K-1, R, 2]
    chain_valid: torch.Tensor | None = None  # [2, K-1, R]


class SceneData:
    """All frames of a prepared scene in memory (float32 tensors on the CPU)."""

    def __init__(self, scene_dir: str | Path, chain_frames: int = 0):
        """chain_frames: K >= 2 also chains the measured flows of every batch's rays to frames i -+ 2..K."""
        scene_dir = Path(scene_dir)
        tp = scene_dir / "transforms.json"
        if not tp.exists():
            raise SceneError(f"{scene_dir} has no transforms.json: run `bullettime prepare` on the clip first")
        tf = read_json(tp)
        frames = tf.get("frames") or []
        if len(frames) < 3:
            raise SceneError(f"{tp} has {len(frames)} frames; training needs at least 3 (prepare a longer clip)")
        if "normalization" not in tf:
            raise SceneError(f"{tp} lacks the normalisation written by `bullettime prepare`; prepare the scene "
                             "again with this version")
        cams = []
        for k, f in enumerate(frames):
            try:
                cams.append(Intrinsics.of_frame(tf, f))
            except KeyError as e:
                raise SceneError(f"{tp}: frame {k} has no {e} (intrinsics fl_x, fl_y, cx, cy, w, h), neither of its "
                                 "own nor for all frames; prepare the scene again with this version") from e
        if len({(c.width, c.height) for c in cams}) > 1:
            raise SceneError(f"{tp}: frames of different sizes ({sorted({(c.width, c.height) for c in cams})}); "
                             "prepare the capture again, which resizes every frame to one working size")
        c2w = normalize_poses(np.array([f["transform_matrix"] for f in frames], dtype=np.float64),
                              tf["normalization"])
        times = np.array([f["time"] for f in frames], dtype=np.float64)
        if np.any(np.diff(times) <= 0):
            raise SceneError(f"{tp}: frame times must increase strictly")
        intr = view_camera(cams)  # the NDC warp's constants: any fixed camera's, so the view camera's
        self.meta = SceneMeta(cams, c2w, times, tf["normalization"],
                              NDC(2 * intr.fx / intr.width, 2 * intr.fy / intr.height, 1.0),
                              [Path(f["file_path"]).stem for f in frames])
        imgs, ff, fb, fv, bv, masks, disp = [], [], [], [], [], [], []
        for f in frames:
            try:
                img = read_rgb(scene_dir / f["file_path"])
                fl = np.load(scene_dir / f["flow_path"])
                depth = np.load(scene_dir / f["depth_file_path"])
                mask = read_mask(scene_dir / f["mask_path"])
            except (KeyError, OSError, ValueError) as e:
                raise SceneError(f"frame {f.get('file_path')}: missing or unreadable prior ({e}); "
                                 "prepare the scene again") from e
            if img.shape[:2] != (intr.height, intr.width):
                raise SceneError(f"{f['file_path']} is {img.shape[1]}x{img.shape[0]}, transforms.json says "
                                 f"{intr.width}x{intr.height}")
            imgs.append(img.astype(np.float32) / 255.0)
            ff.append(fl["flow_fwd"].astype(np.float32))
            fb.append(fl["flow_bwd"].astype(np.float32))
            fv.append(fl["fwd_valid"])
            bv.append(fl["bwd_valid"])
            masks.append(mask)
            with np.errstate(divide="ignore"):
                disp.append(np.where(np.isfinite(depth) & (depth > 0), 1.0 / depth, 0.0).astype(np.float32))
        t = lambda a, dt=torch.float32: torch.from_numpy(np.stack(a)).to(dt)  # noqa: E731
        self.images = t(imgs)  # [N, H, W, 3]
        self.flow_fwd, self.flow_bwd = t(ff), t(fb)  # [N, H, W, 2]
        self.fwd_valid, self.bwd_valid = t(fv, torch.bool), t(bv, torch.bool)  # [N, H, W]
        self.masks = t(masks, torch.bool)
        self.disparity = t(disp)
        self._mask_pixels = [torch.nonzero(m.reshape(-1)).squeeze(1) for m in self.masks]
        self.chain_frames = chain_frames

        self.train_frames = list(range(self.n_frames))

    @property
    def n_frames(self) -> int:
        return self.images.shape[0]

    def to(self, device) -> "SceneData":
        """Move the frames and priors to `device` (a GPU trainer keeps them there); batches come out on it."""
        for name in ("images", "flow_fwd", "flow_bwd", "fwd_valid", "bwd_valid", "masks", "disparity"):
            setattr(self, name, getattr(self, name).to(device))
        self._mask_pixels = [p.to(device) for p in self._mask_pixels]
        return self

    def hold_out(self, every: int, min_frames: int) -> list[int]:
        """Leave every `every`-th frame out of `sample` (the paper's 9:1 split for every = 10) when the scene has
        at least `min_frames` frames: inner frames k with k % every == every // 2, so each keeps both neighbours
        in training. Returns the held-out frames (none for every = 0 or a shorter scene)."""
        N = self.n_frames
        held = [k for k in range(1, N - 1) if k % every == every // 2] if every > 0 and N >= min_frames else []
        self.train_frames = [k for k in range(N) if k not in held]
        return held

    def sample(self, generator: torch.Generator, rays: int, mining_fraction: float = 0.0) -> Batch:
        """R random rays from one random training frame, `mining_fraction` of them from its motion-mask pixels."""
        N, H, W = self.images.shape[:3]
        i = self.train_frames[int(torch.randint(len(self.train_frames), (1,), generator=generator))]
        n_mine = int(rays * mining_fraction) if len(self._mask_pixels[i]) else 0
        dev = self.images.device  # the draws stay on the CPU generator, so a run's batches are the same anywhere
        flat = torch.randint(H * W, (rays - n_mine,), generator=generator).to(dev)
        if n_mine:
            pick = torch.randint(len(self._mask_pixels[i]), (n_mine,), generator=generator).to(dev)
            flat = torch.cat([flat, self._mask_pixels[i][pick]])
        return self.batch_at(i, flat)

    def batch_at(self, i: int, flat: torch.Tensor) -> Batch:
        """The rays of frame i at flat pixel indices [R]."""
        N, H, W = self.images.shape[:3]
        rows, cols = flat // W, flat % W
        uv = torch.stack([cols, rows], -1).float() + 0.5
        has = torch.tensor([float(i > 0), float(i < N - 1)], device=flat.device)
        flow = torch.stack([self.flow_bwd[i, rows, cols], self.flow_fwd[i, rows, cols]])
        valid = torch.stack([self.bwd_valid[i, rows, cols], self.fwd_valid[i, rows, cols]]).float() * has[:, None]
        disp = self.disparity[i, rows, cols]
        chain = chain_valid = None
        if self.chain_frames >= 2:
            tracks = [chain_flows(f, v, i, uv, step, self.chain_frames)
                      for f, v, step in ((self.flow_bwd, self.bwd_valid, -1), (self.flow_fwd, self.fwd_valid, 1))]
            chain, chain_valid = torch.stack([c for c, _ in tracks]), torch.stack([v for _, v in tracks]).float()
        return Batch(i, uv, self.images[i, rows, cols], flow, valid, has, disp, disp > 0, self.masks[i, rows, cols],
                     chain, chain_valid)
