"""A run's source frames, which its textured renders draw their colour from, and the texturing of one view.

Written once when training ends (`write_sources`; `ensure_sources` writes them for an older run):
    run/sources/sources.json       the training step the maps were rendered at, the frames, their sizes and the
                                   scene's typical depth
    run/sources/images/NAME.png    each frame at the working size (the scene's images/)
    run/sources/images_full/NAME.png  each frame at the clip's own size, where prepare kept one larger than that
    run/sources/masks/NAME.png     its motion mask, with the subject's silhouette where prepare found one: what
                                   is not the static scene in that frame
    run/sources/subject_masks/NAME.png  the subject's silhouette (the scene's subject/), where prepare found one
    run/sources/maps/NAME.npz      depth [H, W] float16: the view-axis depth (normalised world units) of the run's
                                   own render of the frame at its camera and time (the surface,
                                   `rendering.surface_depth`): what every later render tests visibility against;
                                   blur [H, W] float16: the blur kernel's spread at each pixel (pixels; absent
                                   without a kernel)
    run/sources/moment/            the frozen moment's coloured points for a shot designer (`moment`)
    run/sources/live/              the baked geometry as the page's live player draws it (`live_scene`)
    run/sources/subject/           the subject layer: the subject's silhouette (prepare's) and placed depth per
                                   frame (`subject.layer`)
The images and masks are hard links to the scene's where the filesystem allows (else copies), so a run renders
from its own folder on any host, as its checkpoints do.

`ViewTexture` textures one output view with the functions of `texturing`: static content from the source
frames nearest in viewing direction (never from inside their motion masks), dynamic content at time n from
frame n (and, with `texture.dynamic_neighbours`, frames n -+ 1, its points carried there by the scene flow).
"""
from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from nsff_core import rendering as vr
from nsff_core import texturing as tx
from nsff_core.cache import LRUCache
from nsff_core.config import Config, SubjectConfig, TextureConfig
from nsff_core.files import partial_folder, read_json, replace_folder, write_json
from nsff_core.images import read_mask, read_rgb, static_weight, write_mask
from nsff_core.model import NSFFModel
from nsff_core.live_scene import LIVE, write_live
from nsff_core.moment import MOMENT, Carry, write_moment
from nsff_core.progress import Progress, silent
from nsff_core.rays import NDCRays, ndc_to_world, pixel_centres, world_to_ndc
from nsff_core.scene_data import SceneMeta
from nsff_core.subject.layer import SILHOUETTES, SubjectLayer, bake_subject

SOURCES = "sources"  # the folder in a run
# a neighbour frame's view of a moving point weighs as a view this much further off in angle (radians): its
# point is carried there by a learnt scene flow, frame n's is where the field put it
_NEIGHBOUR_PENALTY = 0.05
# a layer (or the share of a dynamic layer frame n leaves untextured) of less opacity than this is not looked up:
# it cannot change its pixel by more than this
_UNSEEN = 0.01


class SourcesError(RuntimeError):
    """A run whose source frames cannot be read or made; the message says what to do."""


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:  # another filesystem (a bucket's scratch copy), or links not allowed
        shutil.copyfile(src, dst)


@torch.no_grad()
def frame_depth(model: NSFFModel, j: int, band: float, chunk: int = 8192) -> np.ndarray:
    """The view-axis depth [H, W] (normalised world units) of the run's render of frame j at its own camera and
    time: the surface of its blended weights (`rendering.surface_depth`)."""
    intr, c2w = model.meta.frame_intrinsics[j], model.c2w[j]
    uv = pixel_centres(intr.width, intr.height, c2w.device)
    t = SceneMeta.field_time(model.meta.times[j])
    out = []
    for k in range(0, uv.shape[0], chunk):
        rays = model.ndc_rays(c2w, uv[k:k + chunk], intr.fx, intr.fy, intr.cx, intr.cy)
        s = model.render_mode(rays, t, "full", layers=band)["s"]
        X = ndc_to_world(rays.origins + s[:, None] * rays.directions, model.meta.ndc)
        out.append(-((X - c2w[:3, 3]) @ c2w[:3, :3])[:, 2])  # along the camera's -z axis
    return torch.cat(out).reshape(intr.height, intr.width).cpu().numpy()


@torch.no_grad()
def frame_blur(model: NSFFModel, j: int, chunk: int = 16384) -> np.ndarray | None:
    """The blur kernel's spread [H, W] (pixels) over frame j: sqrt(sum_q w_q |p_q - p_mean|^2) of its kernel
    points p_q with weights w_q (Deblur-NeRF's kernel, design note section 4). None for a run without a kernel."""
    if model.kernel is None:
        return None
    intr = model.meta.frame_intrinsics[j]
    uv = pixel_centres(intr.width, intr.height, model.c2w.device)
    out = []
    for k in range(0, uv.shape[0], chunk):
        part = uv[k:k + chunk]
        kr = model.kernel(torch.full((part.shape[0],), j, device=part.device), part, intr.width, intr.height)
        mean = (kr.weights[..., None] * kr.pixel_offsets).sum(1, keepdim=True)
        out.append((kr.weights * ((kr.pixel_offsets - mean) ** 2).sum(-1)).sum(-1).sqrt())
    return torch.cat(out).reshape(intr.height, intr.width).cpu().numpy()


def write_sources(model: NSFFModel, scene_dir: str | Path, run_dir: str | Path, cfg: TextureConfig,
                  untrained: list[int] = (), progress: Progress = silent, subject: SubjectConfig | None = None
                  ) -> Path:
    """Render every frame's depth (and blur) map at the model's step and gather the frames' images and masks into
    run_dir/sources (replacing an older set whole, never leaving half of one). `untrained`: frames held out of
    training, whose blur embedding was never fitted: they get the trained frames' median blur."""
    scene_dir, run_dir = Path(scene_dir), Path(run_dir)
    tf = read_json(scene_dir / "transforms.json")
    frames, names = tf["frames"], model.meta.names
    if [Path(f["file_path"]).stem for f in frames] != names:
        raise SourcesError(f"{scene_dir} does not hold the frames the run was trained on: render from the scene it "
                           "was trained on")
    tmp = partial_folder(run_dir, SOURCES)
    (tmp / "maps").mkdir()
    depth_medians, blur_medians = [], []
    for j, f in enumerate(frames):
        progress("sources", j / len(frames), f"depth of source frame {j + 1}/{len(frames)}, for the textured renders")
        _link(scene_dir / f["file_path"], tmp / "images" / f"{names[j]}.png")
        if f.get("full_file_path"):
            _link(scene_dir / f["full_file_path"], tmp / "images_full" / f"{names[j]}.png")
        if f.get("subject_mask_path"):  # the subject, moving or not, is never the static scene's colour
            _link(scene_dir / f["subject_mask_path"], tmp / SILHOUETTES / f"{names[j]}.png")
            write_mask(tmp / "masks" / f"{names[j]}.png",
                       read_mask(scene_dir / f["mask_path"]) | read_mask(scene_dir / f["subject_mask_path"]))
        else:
            _link(scene_dir / f["mask_path"], tmp / "masks" / f"{names[j]}.png")
        depth, blur = frame_depth(model, j, cfg.surface_band), frame_blur(model, j)
        maps = {"depth": depth.astype(np.float16)}
        if blur is not None:
            maps["blur"] = blur.astype(np.float16)
            if j not in untrained:
                blur_medians.append(float(np.median(blur)))
        np.savez(tmp / "maps" / f"{names[j]}.npz", **maps)
        if (depth > 0).any():
            depth_medians.append(float(np.median(depth[depth > 0])))
    for j in untrained if blur_medians else ():
        maps = dict(np.load(tmp / "maps" / f"{names[j]}.npz"))
        maps["blur"] = np.full_like(maps["blur"], np.median(blur_medians))
        np.savez(tmp / "maps" / f"{names[j]}.npz", **maps)
    full = tf.get("full_size")
    write_json(tmp / "sources.json", {
        "step": int(model.step), "written": time.time(), "names": names,
        "times": [float(t) for t in model.meta.times],
        "size": [model.meta.frame_intrinsics[0].width, model.meta.frame_intrinsics[0].height],
        "full_size": full if full and any(f.get("full_file_path") for f in frames) else None,
        "typical_depth": float(np.median(depth_medians)) if depth_medians else 1.0})
    progress("sources", 0.98, "the subject's placement in every frame")
    _bake_subject(tmp, model, subject or SubjectConfig())
    progress("sources", 1.0, f"{len(frames)} source frames ready for textured renders")
    progress(MOMENT, 0.0, "the frozen moments, for the shot designer")
    _write_moment(tmp, model, cfg)
    _write_live(tmp, model, cfg, subject or SubjectConfig())
    final = replace_folder(tmp, run_dir / SOURCES)
    progress(MOMENT, 1.0, "the frozen moments are ready")
    return final


def sources_state(run_dir: str | Path, model: NSFFModel) -> str:
    """"ready", "missing" or "stale" (rendered at another step than the model's, or for other frames)."""
    p = Path(run_dir) / SOURCES / "sources.json"
    if not p.is_file():
        return "missing"
    info = read_json(p)
    return "ready" if info.get("step") == model.step and info.get("names") == model.meta.names else "stale"


def ensure_sources(run_dir: str | Path, model: NSFFModel, progress: Progress = silent,
                   exclude: list[int] = ()) -> "SourceFrames":
    """The run's source frames, written first from the scene it was trained on (run.json) when they are missing or
    older than the model (a run trained before textured renders existed, or resumed since)."""
    run_dir = Path(run_dir)
    cfg, subject = texture_config(run_dir), subject_config(run_dir)
    if sources_state(run_dir, model) != "ready":
        scene = Path(read_json(run_dir / "run.json")["scene"])
        if not (scene / "transforms.json").is_file():
            raise SourcesError(f"{run_dir} has no source frames for its step {model.step} and its scene {scene} is "
                               "not here to make them from: render with the fields' colours only (--field-only), or "
                               "give the run its scene back")
        write_sources(model, scene, run_dir, cfg, _held_out(run_dir, model), progress, subject)
    else:
        if not SubjectLayer.baked(run_dir / SOURCES):  # sources written before subject layers
            _bake_subject(run_dir / SOURCES, model, subject)
        if not (run_dir / SOURCES / MOMENT / "moment.json").is_file():  # sources written before frozen moments
            _write_moment(run_dir / SOURCES, model, cfg)
        if not (run_dir / SOURCES / LIVE / "live.json").is_file():  # sources written before the live player
            _write_live(run_dir / SOURCES, model, cfg, subject)
    return SourceFrames(run_dir, model, cfg, exclude, subject)


def _bake_subject(folder: Path, model: NSFFModel, cfg: SubjectConfig) -> Path:
    return bake_subject(folder, model.c2w.double().cpu().numpy(), model.meta.frame_intrinsics, cfg)


def _write_moment(folder: Path, model: NSFFModel, cfg: TextureConfig) -> Path:
    meta = model.meta
    return write_moment(folder, meta.world_cameras(), float(meta.normalization["scale"]), meta.frame_intrinsics,
                        cfg.mask_dilate_px, carry=scene_flow_carry(model))


def _write_live(folder: Path, model: NSFFModel, cfg: TextureConfig, subject: SubjectConfig) -> Path:
    meta = model.meta
    return write_live(folder, meta.world_cameras(), np.asarray(meta.normalization["average_pose"]),
                      float(meta.normalization["scale"]), meta.frame_intrinsics, cfg, subject, meta.ndc.near)


def scene_flow_carry(model: NSFFModel, chunk: int = 65536) -> Carry:
    """`moment.Carry` from the run's dynamic field: points of frame n in the frame of transforms.json -> NDC, moved
    by alpha times its scene flow to frame n -+ 1 (an NDC offset, NSFF's fractional-time splatting's), and back."""
    meta = model.meta
    to_norm = np.linalg.inv(np.asarray(meta.normalization["average_pose"], dtype=np.float64))
    to_world = np.asarray(meta.normalization["average_pose"], dtype=np.float64)
    s = float(meta.normalization["scale"])
    device = model.c2w.device

    @torch.no_grad()
    def carry(points: np.ndarray, n: int, direction: int, alpha: float) -> np.ndarray:
        out = []
        for k in range(0, len(points), chunk):
            p = points[k:k + chunk].astype(np.float64)
            xn = (p @ to_norm[:3, :3].T + to_norm[:3, 3]) * s
            x = world_to_ndc(torch.from_numpy(xn).float().to(device), meta.ndc)
            d = torch.zeros_like(x)
            d[:, 2] = -1.0  # view directions: the flow does not depend on them
            flows = model.query_dynamic(x[:, None], SceneMeta.field_time(meta.times[n]), d, 0.0)
            flow = (flows.flow_fwd if direction > 0 else flows.flow_bwd)[:, 0]
            moved = ndc_to_world(x + alpha * flow, meta.ndc).double().cpu().numpy() / s
            out.append(moved @ to_world[:3, :3].T + to_world[:3, 3])
        return np.concatenate(out) if out else points
    return carry


def _run_config(run_dir: str | Path) -> Config:
    p = Path(run_dir) / "config.json"
    return Config.load(p) if p.is_file() else Config()


def texture_config(run_dir: str | Path) -> TextureConfig:
    return _run_config(run_dir).texture


def subject_config(run_dir: str | Path) -> SubjectConfig:
    return _run_config(run_dir).subject


def _held_out(run_dir: Path, model: NSFFModel) -> list[int]:
    names = read_json(run_dir / "run.json").get("held_out_frames") or []
    return [model.meta.names.index(n) for n in names if n in model.meta.names]


@dataclass
class Gathered:
    """K source frames' tensors for one view: frames [K] indices, c2w [K, 4, 4] (normalised), intr [K, 4] (fx, fy,
    cx, cy at the working size), depth [K, 1, H, W] (their rendered depth), aux [K, 3, H, W] (the weight a
    static point there may take: 1 outside the grown motion mask, softly; sharpness; the motion mask itself),
    images [K, 3, H', W']."""

    frames: list[int]
    c2w: torch.Tensor
    intr: torch.Tensor
    depth: torch.Tensor
    aux: torch.Tensor
    images: torch.Tensor


class SourceFrames:
    """A run's source frames (run/sources), read lazily and kept in a small cache: a long shot over a long clip
    touches each frame a few views in a row. `exclude`: frames never to take colour from (a frame's own
    held-out score must not see the frame). `subject_layer`: the run's subject layer where it has one and its
    config (`subject`, the run's own when None) draws it; else None."""

    def __init__(self, run_dir: str | Path, model: NSFFModel, cfg: TextureConfig | None = None,
                 exclude: list[int] = (), subject: SubjectConfig | None = None):
        self.folder = Path(run_dir) / SOURCES
        if sources_state(run_dir, model) != "ready":
            raise SourcesError(f"{run_dir} has no source frames for step {model.step}: `ensure_sources` makes them")
        self.info = read_json(self.folder / "sources.json")
        self.model, self.meta = model, model.meta
        self.cfg = cfg or texture_config(run_dir)
        self.device = model.c2w.device
        self.width, self.height = self.info["size"]
        self.full_size = self.info.get("full_size")
        self.usable = [j for j in range(len(self.meta.names)) if j not in set(exclude)]
        self._maps, self._images, self._gathered = LRUCache(64), LRUCache(16), LRUCache(2)
        self.baked = None  # the renderer of their baked geometry, made when first asked for (`baked_render`)
        subject = subject or subject_config(run_dir)
        self.subject_layer = (SubjectLayer(self.folder, model.c2w, self.meta.frame_intrinsics, subject, exclude)
                              if subject.layer and SubjectLayer.present(self.folder) else None)

    def _frame_maps(self, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        name = self.meta.names[j]
        maps = np.load(self.folder / "maps" / f"{name}.npz")
        depth = maps["depth"].astype(np.float32)
        moving = read_mask(self.folder / "masks" / f"{name}.png")
        static_ok = static_weight(moving, self.cfg.mask_dilate_px)
        blur = maps["blur"].astype(np.float32) if "blur" in maps else np.zeros_like(depth)
        sharp = tx.sharpness(torch.from_numpy(blur), self.cfg.blur_px).numpy()
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(self.device)  # noqa: E731
        return t(depth)[None], torch.stack([t(static_ok), t(sharp), t(moving.astype(np.float32))])

    def _frame_image(self, j: int, full: bool) -> torch.Tensor:
        folder = "images_full" if full else "images"
        img = read_rgb(self.folder / folder / f"{self.meta.names[j]}.png")
        return torch.from_numpy(img).to(self.device).permute(2, 0, 1).float() / 255.0

    def maps(self, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Frame j's depth [1, H, W] and aux [3, H, W] (`Gathered`'s), without its image."""
        return self._maps.get_or(j, lambda: self._frame_maps(j))

    def image(self, j: int, full: bool = False) -> torch.Tensor:
        """Frame j's image [3, H', W'] (at the clip's own size with `full`, where the sources have it)."""
        full = full and self.full_size is not None
        return self._images.get_or((j, full), lambda: self._frame_image(j, full))

    def gather(self, frames: list[int], full: bool = False) -> Gathered | None:
        """The tensors of `frames` (images at the clip's own size with `full`, where the sources have it); None for
        no frames. A shot's neighbouring views share their frames: the last two gathers are kept (not to be
        written to)."""
        if not frames:
            return None
        return self._gathered.get_or((tuple(frames), full), lambda: self._gather(list(frames), full))

    def _gather(self, frames: list[int], full: bool) -> Gathered:
        maps = [self.maps(j) for j in frames]
        cams = [self.meta.frame_intrinsics[j] for j in frames]
        return Gathered(frames, self.model.c2w[frames],
                        torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in cams], device=self.device),
                        torch.stack([m[0] for m in maps]), torch.stack([m[1] for m in maps]),
                        torch.stack([self.image(j, full) for j in frames]))

    def nearest(self, c2w: torch.Tensor, k: int) -> list[int]:
        """The k usable frames whose cameras see the point the view c2w [4, 4] (normalised) looks at, at the scene's
        typical depth, from the directions nearest the view's."""
        eye, forward = c2w[:3, 3], -c2w[:3, 2]
        target = eye + self.info["typical_depth"] * forward / forward.norm()
        centres = self.model.c2w[self.usable, :3, 3]
        angle = tx.ray_angles(target.expand(len(self.usable), 1, 3), eye, centres)[:, 0]
        return [self.usable[i] for i in torch.argsort(angle)[:k].tolist()]

    def has_full_for(self, height: int) -> bool:
        """Whether an output `height` pixels high is sharper drawn from the clip's own frames than the working ones."""
        return self.full_size is not None and height > self.height


class ViewTexture:
    """The texturing of one output view c2w [4, 4] (normalised) at the time of frame n + r (0 <= r < 1): the
    frames it draws from are gathered once, then `shade` (a plain render's layers, r = 0) and `layer_colours`
    (splatting's per-ray layers) recolour any batch of its rays.

    A static layer takes the colour of the nearest sources that see its surface point. A dynamic layer at frame
    f's time takes frame f's colour where f sees its point and the layer is one thin surface
    (`texturing.thickness_weight`); what f does not confirm (static content the dynamic field holds, ghosts of a
    mover smeared along the rays that saw it) takes the static sources' colour where their depth surfaces cross
    the ray near it, outside f's motion mask. `candidates`: how many of the nearest sources its static content
    may come from (the texture config's by default)."""

    def __init__(self, sources: SourceFrames, c2w: torch.Tensor, height: int, n: int, r: float = 0.0,
                 candidates: int | None = None):
        self.src, self.cfg, self.n = sources, sources.cfg, n
        self.eye = c2w[:3, 3]
        full = sources.has_full_for(height)
        nearest = sources.nearest(c2w, candidates or self.cfg.candidates)
        self.static = sources.gather(nearest, full)
        self._nearest, self._full, self._r = nearest, full, r

    # the rest is gathered when first read: the rasterised render colours only static points
    @cached_property
    def background(self) -> Gathered | None:
        """The nearest few, where the background behind a dynamic layer is looked for (each costs a lookup a depth)."""
        return self.src.gather(self._nearest[:self.cfg.blend + 1], self._full)

    @cached_property
    def dynamic(self) -> dict[int, Gathered | None]:
        """Frame f's (and its neighbours', with `dynamic_neighbours`) for each frame f the view's time lies between."""
        N, ok, out = len(self.src.meta.names), set(self.src.usable), {}
        for f in self._frames():
            near = [f - 1, f + 1] if self.cfg.dynamic_neighbours else []
            out[f] = self.src.gather([j for j in [f, *near] if 0 <= j < N and j in ok], self._full)
        return out

    @cached_property
    def gate(self) -> dict[int, Gathered | None]:
        """Whose motion mask says where frame f's time has movers: f's own, else its neighbours' (a held-out f)."""
        N, ok = len(self.src.meta.names), set(self.src.usable)
        return {f: self.src.gather([f] if f in ok else [j for j in (f - 1, f + 1) if 0 <= j < N and j in ok])
                for f in self._frames()}

    def _frames(self) -> tuple[int, ...]:
        return (self.n, self.n + 1) if self._r > 0 else (self.n,)

    def _lookup(self, g: Gathered, X: torch.Tensor, in_mask_ok: bool
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each of g's sources' view of its own point X [K, R, 3] (world): colours [K, R, 3], how surely it sees the
        point [K, R], its sharpness there [K, R]."""
        W, H = self.src.width, self.src.height
        uv, z = tx.project_into(X, g.c2w, g.intr)
        seen = tx.sample_maps(g.depth, uv, W, H, "nearest")[..., 0]  # nearest: no depth between two surfaces
        aux = tx.sample_maps(g.aux, uv, W, H)
        sees = tx.depth_agreement(z, seen, self.cfg.depth_tolerance, self.src.meta.ndc.near) * \
            tx.inside_weight(uv, W, H)
        if not in_mask_ok:
            sees = sees * aux[..., 0]
        return tx.sample_maps(g.images, uv, W, H), sees, aux[..., 1]

    def _blend(self, g: Gathered, X: torch.Tensor, colours, sees, sharp, k: int, extra: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """ULR blend of g's views colours [K, R, 3] of points X [K, R, 3] (or [1, R, 3]: the same point for every
        view); `extra` [K, 1] adds to the penalties."""
        centres = g.c2w[:, :3, 3]
        penalty = tx.ray_angles(X, self.eye, centres) + \
            self.cfg.resolution_weight * tx.resolution_penalty(X, self.eye, centres)
        if extra is not None:
            penalty = penalty + extra
        return tx.blend_sources(colours, tx.ulr_weights(penalty, sees, k) * sharp, sees)

    def colour_static(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Static surface points X [R, 3] (world) -> (texture [R, 3], confidence [R])."""
        g = self.static
        if g is None:
            return torch.zeros_like(X), X.new_zeros(X.shape[0])
        colours, sees, sharp = self._lookup(g, X.expand(len(g.frames), *X.shape), in_mask_ok=False)
        return self._blend(g, X[None], colours, sees, sharp, self.cfg.blend)  # one point for all: broadcast

    def colour_dynamic(self, f: int, x_ndc: torch.Tensor, viewdirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points x_ndc [R, 3] (NDC) where the dynamic content of frame f's time lies along the rays -> (texture
        [R, 3], confidence [R]) from frame f, and its neighbours with the points carried by the scene flow."""
        g, meta = self.dynamic[f], self.src.meta
        if g is None:
            return torch.zeros_like(x_ndc), x_ndc.new_zeros(x_ndc.shape[0])
        points = {f: x_ndc}
        if len(g.frames) > 1 or g.frames[0] != f:
            out = self.src.model.query_dynamic(x_ndc[:, None], SceneMeta.field_time(meta.times[f]), viewdirs, 0.0)
            points.update({f - 1: x_ndc + out.flow_bwd[:, 0], f + 1: x_ndc + out.flow_fwd[:, 0]})
        X = torch.stack([ndc_to_world(points[j], meta.ndc) for j in g.frames])
        colours, sees, sharp = self._lookup(g, X, in_mask_ok=True)
        extra = torch.tensor([[0.0 if j == f else _NEIGHBOUR_PENALTY] for j in g.frames], device=X.device)
        return self._blend(g, X, colours, sees, sharp, len(g.frames), extra)

    def colour_background(self, rays: NDCRays, s: torch.Tensor, f: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The nearest static sources' colour where their own depth surfaces cross the rays within
        `background_band` of s [R] (NDC), outside their motion masks and where frame f's mask sees no mover at the
        rays' points -> (texture [R, 3], confidence [R])."""
        g, gate, meta = self.background, self.gate[f], self.src.meta
        R = s.shape[0]
        if g is None or gate is None:
            return rays.origins.new_zeros(R, 3), s.new_zeros(R)
        W, H, K, band = self.src.width, self.src.height, len(g.frames), self.cfg.background_band
        ss = (s[:, None] + torch.linspace(-band, band, self.cfg.background_steps, device=s.device)).clamp(0, 1 - 1e-4)
        X = ndc_to_world(rays.origins[:, None] + ss[..., None] * rays.directions[:, None], meta.ndc)  # [R, M, 3]
        uv, z = tx.project_into(X.reshape(1, -1, 3).expand(K, -1, -1), g.c2w, g.intr)
        seen = tx.sample_maps(g.depth, uv, W, H)[..., 0]
        valid = ((z > 0) & (seen > 0) & (tx.inside_weight(uv, W, H) > 0)).reshape(K, R, -1)
        gap = tx.disparity_gap(z, seen, meta.ndc.near).reshape(K, R, -1)
        s_cross, found = tx.surface_crossings(gap, valid, ss)
        Xc = ndc_to_world(rays.origins + s_cross[..., None] * rays.directions, meta.ndc)  # [K, R, 3]
        uv, _ = tx.project_into(Xc, g.c2w, g.intr)
        aux = tx.sample_maps(g.aux, uv, W, H)
        sees = found * (1 - (s_cross - s).abs() / max(band, 1e-6)).clamp(0, 1) * tx.inside_weight(uv, W, H) * aux[..., 0]
        colour, conf = self._blend(g, Xc, tx.sample_maps(g.images, uv, W, H), sees, aux[..., 1], self.cfg.blend)
        x = ndc_to_world(rays.origins + s[:, None] * rays.directions, meta.ndc)
        uv_f, _ = tx.project_into(x.expand(len(gate.frames), R, 3), gate.c2w, gate.intr)
        moving = tx.sample_maps(gate.aux[:, 2:3], uv_f, W, H)[..., 0].max(0).values
        return colour, conf * (1 - moving)

    def static_layer(self, rays: NDCRays, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(texture [R, 3], confidence [R]) of the static layer whose surface lies at s [R] along the rays."""
        return self.colour_static(ndc_to_world(rays.origins + s[:, None] * rays.directions, self.src.meta.ndc))

    def dynamic_layer(self, rays: NDCRays, s: torch.Tensor, thickness: torch.Tensor, opacity: torch.Tensor, f: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """(texture [R, 3], confidence [R]) of frame f's dynamic layer at s [R] along the rays, `thickness` [R]
        deep, of `opacity` [R]: frame f's where it sees the layer as one surface, the static background's in what
        is left (looked up only where what is left shows: the lookup is the costliest part of a textured render)."""
        tex, conf = self.colour_dynamic(f, rays.origins + s[:, None] * rays.directions, rays.viewdirs)
        conf = conf * tx.thickness_weight(thickness, self.cfg.dynamic_thickness)
        back, conf_back = torch.zeros_like(tex), torch.zeros_like(conf)
        left = torch.nonzero((1 - conf) * opacity > _UNSEEN).squeeze(1)
        if left.numel():
            sub = NDCRays(rays.origins[left], rays.directions[left], rays.viewdirs[left])
            back[left], conf_back[left] = self.colour_background(sub, s[left], f)
        return tx.first_then(tex, conf, back, conf_back)

    def shade(self, rays: NDCRays, out: dict[str, torch.Tensor]) -> torch.Tensor:
        """The textured colour [R, 3] of rays from `NSFFModel.render_mode(..., layers=band)` at frame n's time:
        each layer it returned recoloured (`texturing.recolour_layer`)."""
        rgb = torch.zeros_like(out["rgb"])
        for layer in ("static", "dynamic"):
            if f"{layer}_rgb" not in out:
                continue
            premult, opacity, s = out[f"{layer}_rgb"], out[f"{layer}_opacity"], out[f"{layer}_s"]
            tex, conf = torch.zeros_like(premult), torch.zeros_like(opacity)
            shown = torch.nonzero(opacity > _UNSEEN).squeeze(1)  # a layer too faint to see is not looked up
            sub = NDCRays(rays.origins[shown], rays.directions[shown], rays.viewdirs[shown])
            tex[shown], conf[shown] = (self.static_layer(sub, s[shown]) if layer == "static" else
                                       self.dynamic_layer(sub, s[shown], out[f"{layer}_spread"][shown],
                                                          opacity[shown], self.n))
            rgb += tx.recolour_layer(premult, opacity, tex, conf)
        return rgb

    def layer_colours(self, rays: NDCRays, s: torch.Tensor, weights: torch.Tensor, rgb: torch.Tensor,
                      frame: int | None) -> torch.Tensor:
        """Every sample's colour rgb [R, S, 3] along rays sampled at s [R, S] recoloured as its layer's (compositing
        weights [R, S]) surface is textured: static content (frame None) or frame `frame`'s dynamic content.
        What splatting moves and composites, so each layer gets one textured colour a ray, as `shade` gives it."""
        surface = vr.surface_depth(weights, s, self.cfg.surface_band)
        tex, conf = (self.static_layer(rays, surface) if frame is None else
                     self.dynamic_layer(rays, surface, vr.weight_spread(weights, s), weights.sum(-1), frame))
        c = conf[:, None, None]
        return c * tex[:, None] + (1.0 - c) * rgb
