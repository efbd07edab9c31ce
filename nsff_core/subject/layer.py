"""A run's subject layer: baked once beside its sources, drawn into any view at any time.

Baked (`bake_subject`, from the subject's silhouettes prepare found, with the depth maps and cameras; without
them no subject) into sources/subject/:
    subject.json     per frame, each subject there: its id, area, every placement cue with its spread, the depth
                     chosen (smoothed over time), the cue that weighed most, its centroid in 3D (normalised world)
    NAME.npz         alpha [H, W] float16 (the subjects' soft silhouettes), depth [H, W] float16 (view-axis,
                     normalised: the placement less the bulge; 0 outside), label [H, W] int16 (subject id)
Drawn (`SubjectLayer.draw`): at time t the frame nearest t gives the subject, its pixels lifted by the baked
depth as a mesh (split at depth steps, `raster.grid_triangles`), carried toward the neighbouring frame by its
centroid's track, and rasterised into the view with their colours and soft alpha.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from nsff_core import texturing as tx
from nsff_core.cache import LRUCache
from nsff_core.cameras import Intrinsics, pixel_grid
from nsff_core.config import SubjectConfig
from nsff_core.files import partial_folder, read_json, replace_folder, write_json
from nsff_core.images import read_mask, read_rgb
from nsff_core.raster import grid_triangles, rasterize
from nsff_core.subject import placement as pl
from nsff_core.subject.shape import bulge

SUBJECT = "subject"  # the folder in a run's sources
SILHOUETTES = "subject_masks"  # the sources' folder of prepare's subject silhouettes (`subject.segment`), if any


def soft_alpha(mask: np.ndarray, feather_px: float) -> np.ndarray:
    """A silhouette's soft edge: mask [H, W] bool -> alpha [H, W] in [0, 1], 0.5 + sd / (2 feather_px) clipped,
    sd the signed distance of each pixel's centre to the outline (inside > 0); a hard mask for feather 0."""
    if feather_px <= 0:
        return mask.astype(np.float32)
    m = np.pad(mask.astype(np.uint8), 1)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1] - 0.5
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1] - 0.5
    sd = np.where(mask, inside, -outside)
    return np.clip(0.5 + sd / (2 * feather_px), 0.0, 1.0).astype(np.float32)


def bake_subject(sources: str | Path, c2w: np.ndarray, intrinsics: list[Intrinsics], cfg: SubjectConfig) -> Path:
    """Bake sources/subject (replaced whole) from a sources folder (`sources.write_sources`: its masks, depth
    maps, sources.json) and the frames' normalised cameras c2w [N, 4, 4]."""
    sources = Path(sources)
    info = read_json(sources / "sources.json")
    names, times = info["names"], np.asarray(info["times"], dtype=np.float64)
    depths = np.stack([np.load(sources / "maps" / f"{n}.npz")["depth"].astype(np.float32) for n in names])
    # prepare found the subject (`subject.segment`): it is subject 1. Without it, no layer: movers taken from the
    # motion masks alone were placed 65% off their depth on the room set and cost the whole frame 0.75 dB
    # (docs/subject.md, stop 53); the textured render draws them from the fields, as before
    found = (sources / SILHOUETTES).is_dir()
    labels = np.stack([read_mask(sources / SILHOUETTES / f"{n}.png") if found else np.zeros(d.shape, bool)
                       for n, d in zip(names, depths)]).astype(np.int16)
    placed = pl.place_frames(labels, depths, c2w, intrinsics, times, cfg)
    tmp = partial_folder(sources, SUBJECT)
    frames = []
    for n, name in enumerate(names):
        intr = intrinsics[n]
        depth = np.zeros(labels[n].shape, np.float32)
        alpha = np.zeros(labels[n].shape, np.float32)
        label = np.zeros(labels[n].shape, np.int16)
        subjects = []
        for k, p in sorted(placed[n].items()):
            m = labels[n] == k
            if not np.isfinite(p["depth"]):
                continue
            a = soft_alpha(m, cfg.feather_px)
            ring = (a > 0) & ~m
            d = np.where(m, p["depth"] - bulge(m, p["depth"], intr.fx), 0.0)
            d = np.where(ring, p["depth"], d)  # the soft edge outside the outline at the outline's depth
            nearer = (a > 0) & ((label == 0) | (d < np.where(depth > 0, depth, np.inf)))
            depth[nearer], alpha[nearer], label[nearer] = d[nearer], a[nearer], k
            centre = pl.lift_pixels(np.array(p["centroid_px"]), np.float64(p["depth"]), c2w[n], intr)
            subjects.append({"id": k, **p, "centroid": centre.tolist()})
        np.savez(tmp / f"{name}.npz", alpha=alpha.astype(np.float16), depth=depth.astype(np.float16), label=label)
        frames.append({"name": name, "time": float(times[n]), "subjects": subjects})
    write_json(tmp / "subject.json", {"step": info["step"], "frames": frames,
                                      "subjects": sorted({s["id"] for f in frames for s in f["subjects"]})})
    return replace_folder(tmp, sources / SUBJECT)


class SubjectLayer:
    """A run's baked subject layer (sources/subject), drawn into views. c2w [N, 4, 4] (torch, normalised): the
    frames' cameras; images are read from the sources folder as the textured renders read them. `exclude`:
    frames never drawn from (a held-out frame's score must not see the frame)."""

    def __init__(self, sources: str | Path, c2w: torch.Tensor, intrinsics: list[Intrinsics], cfg: SubjectConfig,
                 exclude: list[int] = ()):
        self.folder = Path(sources)
        self.info = read_json(self.folder / SUBJECT / "subject.json")
        self.c2w, self.intrinsics, self.cfg = c2w, intrinsics, cfg
        self.names = [f["name"] for f in self.info["frames"]]
        self.times = np.array([f["time"] for f in self.info["frames"]])
        self.usable = np.array([j for j in range(len(self.names)) if j not in set(exclude)])
        self.device = c2w.device
        self._meshes = LRUCache(8)  # (frame, full) -> its subject's mesh: a shot's views share their frames

    @staticmethod
    def baked(sources: str | Path) -> bool:
        return (Path(sources) / SUBJECT / "subject.json").is_file()

    @staticmethod
    def present(sources: str | Path) -> bool:
        """Whether the sources' baked layer has the subject prepare found (a clip without one renders as it did
        without layers; so does a run whose layer was baked from motion masks, before stop 53)."""
        return (SubjectLayer.baked(sources) and (Path(sources) / SILHOUETTES).is_dir()
                and bool(read_json(Path(sources) / SUBJECT / "subject.json")["subjects"]))

    def _centroids(self, n: int) -> dict[int, np.ndarray]:
        return {s["id"]: np.array(s["centroid"]) for s in self.info["frames"][n]["subjects"]}

    def _frame_mesh(self, m: int, full: bool) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]:
        """Frame m's subject as a mesh: its pixels' points [P, 3] (world, normalised, float64) at their placed
        depths, their subject labels [P], colours and alpha [P, 4], faces [T, 3] into them; `full`: at the clip's
        own size (its detail, the working size's shape), where the sources have it."""
        baked = np.load(self.folder / SUBJECT / f"{self.names[m]}.npz")
        alpha, depth = baked["alpha"].astype(np.float32), baked["depth"].astype(np.float32)
        label = baked["label"]
        src = self.intrinsics[m]
        folder = "images_full" if full and (self.folder / "images_full").is_dir() else "images"
        rgb = read_rgb(self.folder / folder / f"{self.names[m]}.png").astype(np.float32) / 255.0
        if rgb.shape[:2] != alpha.shape:
            H, W = rgb.shape[:2]
            alpha = cv2.resize(alpha, (W, H), interpolation=cv2.INTER_LINEAR)
            depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
            label = cv2.resize(label, (W, H), interpolation=cv2.INTER_NEAREST)
            src = src.scaled(W, H)
        valid = alpha > 0
        faces = grid_triangles(torch.from_numpy(valid), torch.from_numpy(depth), self.cfg.edge_step)
        keep = np.flatnonzero(valid)  # only the subject's pixels: the faces renumbered onto them
        renumber = torch.full((valid.size,), -1, dtype=torch.long)
        renumber[torch.from_numpy(keep)] = torch.arange(len(keep))
        points = pl.lift_pixels(pixel_grid(src.width, src.height), depth.astype(np.float64),
                                self.c2w[m].double().cpu().numpy(), src).reshape(-1, 3)[keep]
        attrs = torch.cat([torch.from_numpy(rgb.reshape(-1, 3)[keep]), torch.from_numpy(alpha.reshape(-1, 1)[keep])], 1)
        return points, label.reshape(-1)[keep], attrs.to(self.device), renumber[faces].to(self.device)

    def draw(self, c2w: torch.Tensor, intr: Intrinsics, time: float, full: bool = False
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The subject layer of the view c2w [4, 4] (normalised) with camera `intr` at `time` -> (rgb [H, W, 3],
        alpha [H, W], view-axis depth [H, W] (normalised; inf where no subject)). The nearest frame in time gives
        the subject (of the usable frames); `full` reads its colours from the clip's own size (where the sources
        have it)."""
        times, usable = self.times, self.usable
        t = float(np.clip(time, times[usable[0]], times[usable[-1]]))
        i = int(np.argmin(np.abs(times[usable] - t)))
        m = int(usable[i])
        j = i + (1 if t > times[m] else -1)
        other = int(usable[j]) if 0 <= j < len(usable) else m
        share = abs(t - times[m]) / abs(times[other] - times[m]) if other != m and t != times[m] else 0.0
        points, label, attrs, faces = self._meshes.get_or((m, full), lambda: self._frame_mesh(m, full))
        if share > 0:  # carried toward the neighbouring frame along each subject's centroid track
            offset = np.zeros(points.shape)
            here, there = self._centroids(m), self._centroids(other)
            for k, c in here.items():
                if k in there:
                    offset[label == k] = share * (there[k] - c)
            points = points + offset
        X = torch.from_numpy(points[None]).float().to(self.device)
        row = torch.tensor([[intr.fx, intr.fy, intr.cx, intr.cy]], device=self.device)
        uv, z = tx.project_into(X, c2w[None].float(), row)
        verts = torch.cat([uv[0], z[0, :, None]], 1)
        image, zbuf = rasterize(verts, faces, attrs, intr.width, intr.height)
        return image[..., :3], image[..., 3], zbuf


def composite(base: torch.Tensor, base_depth: torch.Tensor, rgb: torch.Tensor, alpha: torch.Tensor,
              depth: torch.Tensor, tolerance: float) -> torch.Tensor:
    """The subject layer over a render: base [H, W, 3] of view-axis depth base_depth [H, W], the layer's rgb
    [H, W, 3], alpha [H, W], depth [H, W] (inf where empty). The layer shows where its depth is at most
    (1 + tolerance) times the base's (a static surface nearer than that hides it) -> [H, W, 3]."""
    shown = alpha * (depth <= (1.0 + tolerance) * base_depth).to(alpha.dtype)
    return shown[..., None] * rgb + (1.0 - shown[..., None]) * base


def sweep_presence(layer: SubjectLayer, c2w: torch.Tensor, intr: Intrinsics, time: float) -> dict:
    """How solid the subject is along a frozen sweep: the layer drawn at the cameras c2w [K, 4, 4] (normalised)
    at `time` -> {"views": K, "coverage": the share of views where the layer covers at least half the area the
    subjects have in the frame it draws from (scaled to the view's size), "opacity": the mean alpha over the drawn
    pixels, "warning": a sentence when coverage < 0.9 or opacity < 0.8, else None}."""
    t = float(np.clip(time, layer.times[layer.usable[0]], layer.times[layer.usable[-1]]))
    m = int(layer.usable[np.argmin(np.abs(layer.times[layer.usable] - t))])
    src = layer.intrinsics[m]
    area = sum(s["area"] for s in layer.info["frames"][m]["subjects"]) * (intr.width * intr.height) / \
        (src.width * src.height)
    covered, alphas = 0, []
    for k in range(len(c2w)):
        alpha = layer.draw(c2w[k], intr, time)[1]
        drawn = alpha[alpha > 0.05]
        covered += int(float(drawn.sum()) >= 0.5 * area) if area > 0 else 0
        if drawn.numel():
            alphas.append(float(drawn.mean()))
    coverage = covered / max(len(c2w), 1)
    opacity = float(np.mean(alphas)) if alphas else 0.0
    warning = None
    if coverage < 0.9 or opacity < 0.8:
        warning = (f"the subject is drawn whole in {covered} of {len(c2w)} views of a frozen sweep at t = {time:g} "
                   f"(mean opacity {opacity:.2f}): the shot may lose it; a clip that keeps the subject in frame and "
                   "apart from the background helps")
    return {"views": len(c2w), "coverage": coverage, "opacity": opacity, "warning": warning}
