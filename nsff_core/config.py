"""Run configuration: dataclasses saved as `config.json` beside every run, and the named presets.

Presets:
    nsff-paper   plain NSFF at the paper's sizes (8x256 MLPs, 128 samples, 1024 rays, lr 5e-4 -> 8e-5)
    rfct-paper   NSFF-RFCT at the paper's sizes: + deformable sparse kernel (N = 5), L_dy, L_Ds, no L_cyc
    nsff-cpu     plain NSFF small enough to train a 256x144 scene on 2 CPU cores in minutes
    rfct-cpu     NSFF-RFCT at the CPU sizes
    nsff-fast    the CPU sizes with a tri-plane static field and the CPU presets' MLP dynamic field, 8 samples
                 from a proposal sampler, 512 rays a step, ReLU density with noise 0.5, the static render supervised
                 outside the motion masks, plane TV
    rfct-fast    NSFF-RFCT at the fast sizes: the service's and the demo's default
Every RFCT addition is its own switch (`kernel.enabled`, `loss.dy`, `loss.ds`, `loss.cycle`), so any
ablation is one `--set key=value` away.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import functools
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any


@dataclass
class DeformConfig:
    """The motion MLP of a deformed dynamic field (`encoding="deform"`): PE(x) and PE(t) -> the offset to the
    canonical space, NSFF's scene flows and disocclusion weights."""

    depth: int = 3  # hidden layers
    width: int = 64  # units a layer
    pos_freqs: int = 4  # frequencies of PE(x): low, the deformation is smooth in space
    time_freqs: int = 6  # frequencies of PE(t)
    lr_scale: float = 1.0  # the motion MLP's learning rate: train.lr's schedule times this
    # its hidden layers' activation: at a grid's lr (3e-2) ReLU units die and the deformation freezes, SiLU
    # keeps them alive (docs/subject.md)
    activation: str = "relu"


@dataclass
class HashConfig:
    """A multi-resolution hash grid (Instant-NGP; `encoding="hash"`, 3D: the static field only)."""

    levels: int = 16  # resolutions, spaced geometrically from min_res to max_res
    features: int = 2  # a level's features
    log2_size: int = 16  # entries of a level's table, log2
    min_res: int = 16  # the coarsest level's resolution
    max_res: int = 512  # the finest level's resolution


@dataclass
class PlaneConfig:
    """K-planes (`encoding="planes"`: tri-planes in 3D, + space-time planes in 4D; also the per-frame planes of
    "frames" and the canonical space of "deform")."""

    features: int = 16  # a plane's features
    min_res: int = 32  # the coarsest scale's resolution, doubled at each further scale
    scales: int = 3  # resolutions, each twice the one before; their features are concatenated
    time_res: int = 0  # rows of the time planes (0: the number of frames)


@dataclass
class FieldConfig:
    """One radiance field MLP (design note section 1), and its encoding's knobs in that encoding's section."""

    depth: int = 8  # hidden layers of the MLP (with a grid encoding: of its head)
    width: int = 256  # units a layer
    skip: int = 4  # the input is concatenated again after this layer
    pos_freqs: int = 10  # frequencies of the positional encoding of x (and t), "frequency" encoding
    dir_freqs: int = 4  # frequencies of the view direction's encoding
    use_viewdirs: bool = True  # colour depends on the view direction
    # how points are encoded: "frequency" (NeRF's, the paper's), "hash" (multi-resolution hash grid, 3D
    # only: the static field), "planes" (K-planes: tri-planes in 3D, + space-time planes in 4D), "deform"
    # (the dynamic field only: tri-planes of a canonical space, reached through the `deform` motion MLP) or
    # "frames" (the dynamic field only: tri-planes of its own for each frame, `planes.time_res` of them)
    encoding: str = "frequency"
    lr_scale: float = 1.0  # this field's learning rate: train.lr's schedule times this (its own optimiser group)
    hash: HashConfig = field(default_factory=HashConfig)
    planes: PlaneConfig = field(default_factory=PlaneConfig)
    deform: DeformConfig = field(default_factory=DeformConfig)


@dataclass
class KernelConfig:
    """The deformable sparse blur kernel (DSK, design note section 4); training only."""

    enabled: bool = False  # on: NSFF-RFCT's blurred pixels (the rfct presets)
    points: int = 5  # N: rays a blurred pixel is composited from (the paper's 5)
    embed_dim: int = 32  # each frame's learnt embedding (the blur differs per frame)
    width: int = 64  # units a layer of the kernel's MLP
    depth: int = 4  # hidden layers of the kernel's MLP
    max_offset_px: float = 10.0  # canonical points are tanh(.) * this
    start_step: int = 1200  # warm-up with plain pinhole rays before the kernel switches on
    # the kernel's own learning rate (Deblur-NeRF's 5e-4), decayed on the run's schedule: its optimiser group
    # runs at lr_schedule(step) * lr / train.lr, whatever rate the fields' grids take
    lr: float = 5e-4


@dataclass
class ProposalConfig:
    """mip-NeRF 360's proposal sampler (Barron et al. 2022) for the fast presets: a small density-only grid
    field of (x, t) is queried at one point in each of `bins` even bins a ray, and the model's samples are
    drawn from its compositing weights, so they gather where the scene is. 0 bins: stratified samples (NSFF)."""

    bins: int = 0  # histogram bins a ray (0: no proposal, stratified samples)
    planes: PlaneConfig = field(default_factory=lambda: PlaneConfig(features=4, scales=2))
    width: int = 16  # the one hidden layer of its density head
    padding: float = 0.01  # the share of probability spread evenly, so empty space is still sampled a little
    importance: float = 1.0  # the share of a ray's samples drawn from the histogram; the rest stay stratified
    start_step: int = 0  # training steps with stratified samples only, while the proposal learns the scene


@dataclass
class ModelConfig:
    static: FieldConfig = field(default_factory=FieldConfig)
    dynamic: FieldConfig = field(default_factory=FieldConfig)
    kernel: KernelConfig = field(default_factory=KernelConfig)
    proposal: ProposalConfig = field(default_factory=ProposalConfig)
    samples: int = 128  # stratified samples per ray in NDC depth (official NSFF: 128, no fine pass)
    # samples per ray at inference, at the bins' midpoints (0: `samples`). The fields are trained with stratified
    # samples, so they are continuous in depth and a render may take more samples than a training step
    render_samples: int = 0
    sigma_noise: float = 1.0  # std of the noise added to raw density during training
    density_activation: str = "relu"  # "relu" (official) or "softplus"


@dataclass
class LossConfig:
    """Weights of eq. 17's terms and NSFF's regularisers; a weight of 0 turns its term off."""

    pho_dynamic: float = 1.0  # MSE of the dynamic-only render (official NSFF, part of L_pho)
    pho_warped: float = 1.0  # L_pho, warped neighbours (eq. 1-2)
    # W_{j->i} in L_pho from the compositing weights of the warped render (official NSFF's compute_2d_prob) or,
    # "reference", of the reference ray's dynamic-only render (this code before issue 19; kept for the ablation)
    pho_weights: str = "warped"
    # L_pho over the two neighbours: "sum" of each neighbour's weighted mean (official NSFF) or "mean", one
    # weighted mean over both (this code before issue 19; kept for the ablation)
    pho_neighbours: str = "sum"
    static_masked: float = 0.0  # static-only render vs observed colour outside the motion mask (not in eq. 17)
    pho_share_step: int = 0  # from this step on L_pho counts pixels by their dynamic share (0: the first decay)
    flow: float = 0.02  # b1 on L_geo (eq. 4-5), flow error in pixels
    # L_geo over longer tracks, at the motion masks' rays: the dynamic-only render's point carried by the field's
    # own scene flows, frame by frame, to frames i -+ 2..chain_frames, against the measured flows chained as far
    # (`flow_chains`); decays as L_data does
    flow_chain: float = 0.0
    chain_frames: int = 4  # the tracks of the multi-frame L_geo reach frames i -+ 2..this
    depth: float = 0.04  # b1 * beta_z on L_z (eq. 6)
    # L_z's residual again over the motion-mask rays alone (normalised over the whole batch): with a learned prior
    # the movers have a depth to follow, but they are a few percent of the rays (docs/depth.md)
    depth_moving: float = 0.0
    # the full render's weight on the motion-mask rays pulled to the prior's depth (`losses.depth_spread_loss`):
    # L_z meets a weight smeared along the ray as well as one on the surface (docs/depth.md)
    depth_spread: float = 0.0
    # whose depth L_z compares with the prior: "dynamic" (official NSFF: the dynamic-only render) or "blended"
    # (the full render, what is seen: the static field's surfaces where the dynamic field is empty)
    depth_of: str = "dynamic"
    data_decay_steps: int = 0  # L_data / 10 every this many steps (0: official 1000 min(max(30, N), 250))
    cycle: float = 1.0  # L_cyc (eq. 3); the paper drops it when the kernel is on
    # deformed dynamic fields: the scene flow's ends meet in the canonical space (NDC L1); it moves the
    # deformation only, the flows learn from the data terms
    canonical: float = 1.0
    kernel_align: float = 0.1  # b2 on L_ali (eq. 13)
    # with the blur kernel on, which renders are compared through it: "all" the terms that compare with input
    # pixels (L_cb, the dynamic-only and the masked static term) or "color", L_cb only (this code before issue
    # 19; kept for the ablation). L_pho's warped renders take the sharp central ray either way
    blurred_terms: str = "all"
    kernel_align_origin: float = 10.0  # lambda_o in eq. 13
    dy: float = 0.0  # b3 on L_dy (eq. 14)
    dy_flow_threshold: float = 0.01  # F_thr: max(|f_prev|, |f_post|) in NDC units
    ds: float = 0.0  # b4 on L_Ds (eq. 15-16)
    ds_window: float = 12 / 128  # eps in NDC depth, a share of the ray's range [0, 1] (paper: 12 of 128 samples)
    # what ds_window is a share of: "ndc", the ray's depth range, or "samples", the ray's count of samples (at
    # least one: with 8 proposal samples the window is one sample; this code before issue 19, for the ablation)
    ds_window_unit: str = "ndc"
    disocclusion: float = 0.1  # NSFF's mean |p| of the disocclusion weights
    min_flow: float = 0.1  # NSFF's minimal scene flow, L1
    spatial_smooth: float = 0.1  # NSFF's scene-flow smoothness between neighbouring samples of a ray
    temporal_smooth: float = 0.1  # NSFF's constant velocity over three frames, |f_fwd + f_bwd|^2
    blend_entropy: float = 1e-3  # NSFF's entropy of the blend weight v (a point is static or dynamic)
    # inside the motion masks the dynamic-only render may not lie behind the static-only one (NDC hinge, not in
    # eq. 17): a seen mover is in front of what it hides, which one moving camera cannot tell otherwise. Off in
    # the presets: on the synthetic set it cost 0.3-0.9 dB in slowed time (docs/subject.md); for a clip whose
    # subject lies behind the background (`bench/subject.py order`), 1.0
    depth_order: float = 0.0
    # K-planes' regularisers of the plane encodings (fast presets; no effect on frequency-encoded fields)
    plane_tv: float = 0.0  # eq. 6 on every space plane of both fields
    plane_time_smooth: float = 0.0  # eq. 7 on the dynamic field's space-time planes
    plane_l1_time: float = 0.0  # eq. 8 on the dynamic field's space-time planes
    proposal: float = 1.0  # mip-NeRF 360's L_prop (eq. 13), trains the proposal field (when model.proposal.bins)


@dataclass
class TrainConfig:
    steps: int = 360_000  # training steps (a run may also stop at a wall time)
    rays: int = 1024  # rays per step, all from one random frame (official NSFF)
    lr: float = 5e-4  # Adam's learning rate at the first step
    lr_final: float = 8e-5  # exponential decay from lr to lr_final over `steps`
    mining_fraction: float = 0.25  # share of rays drawn from motion-mask pixels ...
    mining_steps: int = 30000  # ... during the first this many steps
    chunk: int = 4096  # rays per forward pass when rendering images
    # bf16 autocast of the field MLPs: "auto" where the device does bf16 in hardware, "bf16" always, "off" never
    # (`nsff_core.precision`: emulated bf16 is many times slower than float32)
    amp: str = "off"
    # torch.compile the fields for training (inductor: Triton kernels on CUDA, C++ on CPU); off by default: on
    # the project's CPU it did not pay (docs/speed.md, stop 16), on a GPU it has not been measured
    compile: bool = False
    seed: int = 0  # of the ray sampling and the fields' initialisation
    # the paper's 9:1 split: every holdout_every-th frame (inner frames only) is left out of training, on scenes
    # of at least holdout_min_frames, and scored when training ends (run.json "quality"); 0: train on all
    holdout_every: int = 10
    holdout_min_frames: int = 20  # see holdout_every
    log_every: int = 20  # steps between lines of log.jsonl
    checkpoint_every: int = 1000  # steps between checkpoints (a run resumes from the latest)
    keep_checkpoints: int = 2  # the newest this many are kept
    preview_every: int = 5000  # steps between preview renders (previews/)
    # pixels on the preview's shorter side (its height for a landscape clip), at most the working size's: half the
    # default working height, shown as rendered; 1.1 s at 256x144 on the 2-core CPU (3% of training at the
    # service's 200-step interval)
    preview_height: int = 144

    def __post_init__(self):
        if isinstance(self.amp, bool):  # configs saved before amp had modes: true was the CPU presets' speed choice
            self.amp = "auto" if self.amp else "off"


@dataclass
class TextureConfig:
    """The textured render (`texturing`, `sources`): each output pixel's static and dynamic layer, placed by the
    trained fields, takes its colour from the source frames that see it (unstructured lumigraph weights), the
    fields' colour where none does."""

    candidates: int = 8  # source frames a view's static content may come from: the nearest in viewing direction
    blend: int = 4  # of those, the best this many at each pixel blend (ULR's k; the next one's penalty weighs 0)
    # a source sees a point where the point's NDC disparity (2 near / depth) in that camera is within this of the
    # source's own rendered depth's there (a linear ramp to 0 at the tolerance: a soft edge, no seams)
    depth_tolerance: float = 0.1
    surface_band: float = 0.05  # NDC: the samples this close to a layer's median depth make its surface point
    mask_dilate_px: int = 3  # static content never comes from a source's motion mask grown by this many pixels
    # dynamic content at frame n also from frames n -+ 1, its points carried there by the run's scene flow
    dynamic_neighbours: bool = False
    # a dynamic-layer texture from frame n weighs exp(-(t / this)^2), t the layer's thickness along the ray (NDC,
    # `rendering.weight_spread`): a mover smeared in depth along the rays that saw it has no one surface to
    # texture, and read off at its median its texture lands in fragments
    dynamic_thickness: float = 0.05
    # what frame n does not confirm of the dynamic layer (it holds static content too, and ghosts of the movers
    # at wrong depths) takes the static sources' colour where their own depth surfaces cross the ray within this
    # NDC band of it, outside frame n's motion mask
    background_band: float = 0.3
    background_steps: int = 5  # depths a ray is sampled at over that band to find the crossings
    resolution_weight: float = 0.5  # ULR's resolution penalty, max(0, source distance / view distance - 1), in radians
    # a source pixel the blur kernel spreads over b pixels weighs 1 / (1 + (b / blur_px)^2) against sharper ones
    blur_px: float = 1.0


@dataclass
class SubjectConfig:
    """The subject layer of textured renders (`subject`): the subject prepare found drawn from its own frame,
    opaque, at the depth its placement cues give, over the textured render."""

    layer: bool = True  # textured renders draw it over the textured render of the fields
    window: int = 3  # frames either side whose cameras place a frame's subject (the track and fixation cues)
    smooth_window: int = 2  # frames either side its depths are smoothed over
    feather_px: float = 1.0  # the silhouette's soft edge, pixels either side of its outline
    edge_step: float = 0.1  # a depth step of this share between neighbouring pixels splits its mesh
    # the subject is hidden behind the textured render only where that is nearer by more than this share of depth
    occlusion_tolerance: float = 0.1


@dataclass
class Config:
    preset: str = "nsff-paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(d: dict) -> Config:
        return _from_dict(Config, d)

    def save(self, path: str | Path) -> None:
        from nsff_core.files import write_json
        write_json(path, self.to_json())

    @staticmethod
    def load(path: str | Path) -> Config:
        return Config.from_json(json.loads(Path(path).read_text()))


# keys of earlier versions, where each encoding's knobs sat flat in their field's section: the old name -> the
# section and key they moved to. Configs those versions saved (config.json, checkpoints) and overrides written
# for them (docs/, bench/ scripts) still read.
_MOVED = {**{f"hash_{k}": ("hash", k) for k in ("levels", "features", "log2_size", "min_res", "max_res")},
          **{f"plane_{k}": ("planes", k) for k in ("features", "min_res", "scales", "time_res")}}


def _moved(cls, name: str) -> tuple[str, str] | None:
    """Where an earlier version's key `name` of a `cls` section lives now (None: it did not move)."""
    to = _MOVED.get(name)
    return to if to is not None and to[0] in {f.name for f in fields(cls)} else None


# keys earlier versions saved that no longer mean anything: dropped when their configs are read
_RETIRED = {"SubjectConfig": {"min_fraction"}}  # the motion masks' subjects, no longer drawn (stop 53)


def _from_dict(cls, d: dict):
    d = {k: v for k, v in d.items() if k not in _RETIRED.get(cls.__name__, ())}
    for name in list(d):
        if (to := _moved(cls, name)) is not None:
            d.setdefault(to[0], {})[to[1]] = d.pop(name)
    known = {f.name: f for f in fields(cls)}
    unknown = set(d) - set(known)
    if unknown:
        raise ValueError(f"unknown config keys for {cls.__name__}: {sorted(unknown)}")
    kwargs = {}
    for name, value in d.items():
        t = _field_type(cls, name)
        kwargs[name] = _from_dict(t, value) if dataclasses.is_dataclass(t) else value
    return cls(**kwargs)


def _field_type(cls, name: str):
    return _type_hints(cls)[name]


@functools.cache
def _type_hints(cls) -> dict:
    """A config class's fields' types (resolving the annotations' strings is slow: once a class)."""
    import typing
    return typing.get_type_hints(cls)


def resolve_schedule(cfg: Config, n_frames: int) -> Config:
    """Fill the schedule values left at 0 (automatic) from the clip length, as the official NSFF does."""
    if cfg.loss.data_decay_steps <= 0:
        cfg.loss.data_decay_steps = 1000 * min(max(30, n_frames), 250)
    if cfg.loss.pho_share_step <= 0:
        cfg.loss.pho_share_step = cfg.loss.data_decay_steps
    for planes in (cfg.model.dynamic.planes, cfg.model.proposal.planes):
        if planes.time_res <= 0:  # one row per frame: each frame gets its own time features
            planes.time_res = max(n_frames, 2)
    return cfg


def _nsff_paper() -> Config:
    return Config(preset="nsff-paper")


def _rfct(cfg: Config, name: str) -> Config:
    """NSFF -> NSFF-RFCT: the kernel on (no cycle loss: blur is not reversible), L_dy and L_Ds on."""
    cfg.preset = name
    cfg.model.kernel.enabled = True
    cfg.loss.cycle = 0.0
    cfg.loss.dy = 0.01
    cfg.loss.ds = 0.001
    return cfg


def _nsff_cpu() -> Config:
    small = FieldConfig(depth=4, width=96, skip=2, pos_freqs=8, dir_freqs=2, use_viewdirs=False)
    cfg = Config(preset="nsff-cpu",
                 # ReLU density (official) keeps empty space exactly empty: with softplus the static field
                 # smeared faint density along every ray (static-only renders 3.5 dB worse in a trial)
                 model=ModelConfig(static=small, dynamic=dataclasses.replace(small), samples=32, sigma_noise=0.1,
                                   kernel=KernelConfig(points=3, start_step=300, width=32)),
                 # bf16 autocast where the CPU does bf16 in hardware: 1.7x faster steps on an AMX CPU, the same PSNR
                 # after 600 steps in a trial; float32 elsewhere (`nsff_core.precision`)
                 train=TrainConfig(steps=3000, rays=256, lr=5e-3, lr_final=5e-4, mining_steps=1000, amp="auto",
                                   checkpoint_every=250, preview_every=1000, log_every=10))
    cfg.loss.data_decay_steps = 1500
    cfg.loss.pho_share_step = 1500
    return cfg


def _nsff_fast() -> Config:
    """The CPU sizes, with a grid encoding for the static field (tri-planes, a small head, grid-sized learning
    rates) and the CPU presets' MLP for the dynamic field and its scene flow, both sampled by a proposal
    field. Every loss and the kernel are the same as the CPU presets'. Why each value is what it is, with the
    runs that chose it: docs/speed.md, "Why the fast presets are set as they are"."""
    cfg = _nsff_cpu()
    cfg.preset = "nsff-fast"
    head = {"depth": 2, "width": 64, "skip": 2, "use_viewdirs": False}  # skip >= depth - 1: no re-concat
    # tri-planes, not the hash grid (6x slower in pure PyTorch here), 8 features a plane
    cfg.model.static = FieldConfig(**head, encoding="planes", planes=PlaneConfig(features=8, min_res=32, scales=3))
    # the dynamic field: the CPU presets' frequency-encoded MLP at their lr (5e-3 -> 5e-4), not K-planes
    cfg.model.dynamic = dataclasses.replace(cfg.model.dynamic, lr_scale=1 / 6)
    cfg.train.lr, cfg.train.lr_final = 3e-2, 3e-3  # grids want a high lr
    cfg.train.rays = 512  # a step costs 1.4x of 256 rays' (mostly per-operation overhead on a CPU)
    cfg.model.samples = 8
    # drawn from a proposal field's 16-bin histogram after 400 stratified steps; a quarter stay stratified, so
    # the space in front of the nearest static surface is still sampled (a subject passing there, docs/subject.md)
    cfg.model.proposal = ProposalConfig(bins=16, start_step=400, importance=0.75)
    # ReLU density with training noise of std 0.5 on its raw value: without noise the static field dies
    cfg.model.density_activation = "relu"
    cfg.model.sigma_noise = 0.5
    # the static render supervised outside the motion masks, and K-planes' TV on the space planes: else the
    # grid-encoded dynamic field learns the background first and the static-only render is noise
    cfg.loss.static_masked = 1.0
    cfg.loss.plane_tv = 1e-3
    # L_z on the full render's depth: the dynamic field is empty on the static scene here
    cfg.loss.depth_of = "blended"
    # with a learned depth prior, the movers' weight pulled onto its depth: the frozen orbit's movers +2.3 dB over
    # no prior, +1.3 / +0.8 over the prior with L_z alone (simulated prior, docs/depth.md); inert without one
    # (the classical prior has no depth inside the motion masks)
    cfg.loss.depth_spread = 0.1
    return cfg


TRAINING_PRESETS = {
    "nsff-paper": _nsff_paper,
    "rfct-paper": lambda: _rfct(_nsff_paper(), "rfct-paper"),
    "nsff-cpu": _nsff_cpu,
    "rfct-cpu": lambda: _rfct(_nsff_cpu(), "rfct-cpu"),
    "nsff-fast": _nsff_fast,
    "rfct-fast": lambda: _rfct(_nsff_fast(), "rfct-fast"),
}
DEFAULT_PRESET = "rfct-fast"  # the service's, the workers' and the command line's when none is named
# what a render may show: the full blend, either field alone, or the full render's depth
RENDER_MODES = ("full", "static", "dynamic", "depth")
# how a textured full render is drawn: rasterised from the run's baked geometry (`baked_render`, the shots'
# default: it keeps the movers the ray-marched render loses, docs/baked.md) or ray-marched through the fields (the
# reference it is measured against)
RENDERERS = ("rasterised", "ray-marched")


def preset(name: str) -> Config:
    """A fresh Config for a named preset."""
    if name not in TRAINING_PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(TRAINING_PRESETS)}")
    return TRAINING_PRESETS[name]()


def apply_overrides(cfg: Config, assignments: list[str]) -> Config:
    """Apply `key=value` strings (dotted paths, e.g. `loss.dy=0.02`, `model.kernel.enabled=false`)."""
    for a in assignments:
        if "=" not in a:
            raise ValueError(f"--set expects key=value, got {a!r}")
        key, raw = a.split("=", 1)
        parts = key.strip().split(".")
        obj = cfg
        for p in parts[:-1]:
            if not hasattr(obj, p) or not dataclasses.is_dataclass(getattr(obj, p)):
                raise ValueError(f"unknown config section {p!r} in {key!r}")
            obj = getattr(obj, p)
        if (to := _moved(type(obj), parts[-1])) is not None:  # an earlier version's key
            parts, obj = [*parts[:-1], *to], getattr(obj, to[0])
        if parts[-1] in _RETIRED.get(type(obj).__name__, ()):  # means nothing now: a stored scene's list still runs
            continue
        name = parts[-1]
        if name not in {f.name for f in fields(obj)}:
            valid = ", ".join(f.name for f in fields(obj))
            raise ValueError(f"unknown config key {key!r}; valid keys here: {valid}")
        if dataclasses.is_dataclass(getattr(obj, name)):
            valid = ", ".join(f"{key}.{f.name}" for f in fields(getattr(obj, name)))
            raise ValueError(f"{key!r} is a config section, not a value; set one of its keys: {valid}")
        key = ".".join(parts)
        value = _coerce(_field_type(type(obj), name), raw.strip(), key)
        _check_bounds(key, value)
        setattr(obj, name, value)
    return cfg


# The values an override (--set, the API's config=) may take: each numeric key's [low, high] (the first pattern
# that matches), each text key's choices. Past them a run is no run (0 rays, a zero checkpoint_every that ends
# resuming) or cannot fit in any memory (a field 10^8 wide); every key of Config has an entry (tests check).
RANGES: dict[str, tuple[float, float]] = {
    "model.*.deform.depth": (1, 16), "model.*.deform.width": (4, 1024), "model.*.deform.*_freqs": (0, 16),
    "model.*.deform.lr_scale": (0, 100),
    "model.kernel.points": (1, 16), "model.kernel.embed_dim": (1, 256), "model.kernel.width": (4, 512),
    "model.kernel.depth": (1, 8), "model.kernel.max_offset_px": (0, 100), "model.kernel.start_step": (0, 10**7),
    "model.kernel.lr": (0, 1),
    "model.proposal.bins": (0, 256), "model.proposal.width": (1, 256), "model.proposal.padding": (0, 1),
    "model.proposal.importance": (0, 1), "model.proposal.start_step": (0, 10**7),
    "model.*.depth": (1, 16), "model.*.width": (4, 1024), "model.*.skip": (0, 16), "model.*.pos_freqs": (0, 16),
    "model.*.dir_freqs": (0, 8), "model.*.hash.levels": (1, 32), "model.*.hash.features": (1, 8),
    "model.*.hash.log2_size": (8, 24), "model.*.hash.min_res": (1, 4096), "model.*.hash.max_res": (1, 8192),
    "model.*.planes.features": (1, 64), "model.*.planes.min_res": (2, 1024), "model.*.planes.scales": (1, 6),
    "model.*.planes.time_res": (0, 10_000), "model.*.lr_scale": (0, 100),
    "model.samples": (1, 512), "model.render_samples": (0, 512), "model.sigma_noise": (0, 10),
    "loss.*_steps": (0, 10**8), "loss.*_step": (0, 10**8), "loss.dy_flow_threshold": (0, 1),
    "loss.ds_window": (0, 1), "loss.chain_frames": (2, 32), "loss.*": (0, 10_000),  # the weights
    "train.steps": (1, 10**8), "train.rays": (1, 65_536), "train.lr": (1e-8, 1), "train.lr_final": (0, 1),
    "train.mining_fraction": (0, 1), "train.mining_steps": (0, 10**8), "train.chunk": (1, 2**20),
    "train.seed": (0, 2**32 - 1), "train.holdout_every": (0, 10_000), "train.holdout_min_frames": (0, 10**6),
    "train.log_every": (1, 10**9), "train.checkpoint_every": (1, 10**9), "train.keep_checkpoints": (1, 100),
    "train.preview_every": (1, 10**9), "train.preview_height": (8, 4320),
    "texture.candidates": (1, 64), "texture.blend": (1, 64), "texture.depth_tolerance": (1e-4, 1),
    "texture.surface_band": (0, 1), "texture.mask_dilate_px": (0, 64), "texture.resolution_weight": (0, 100),
    "texture.blur_px": (1e-3, 100), "texture.dynamic_thickness": (1e-4, 10), "texture.background_band": (0, 1),
    "texture.background_steps": (2, 64),
    "subject.window": (2, 64), "subject.smooth_window": (0, 64),
    "subject.feather_px": (0, 16), "subject.edge_step": (0, 10), "subject.occlusion_tolerance": (0, 10),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "model.static.encoding": ("frequency", "hash", "planes"),
    "model.dynamic.encoding": ("frequency", "planes", "deform", "frames"),
    "model.density_activation": ("relu", "softplus"),
    **{f"model.{f}.deform.activation": ("relu", "silu") for f in ("static", "dynamic")},
    "loss.depth_of": ("dynamic", "blended"),
    "loss.pho_weights": ("warped", "reference"),
    "loss.pho_neighbours": ("sum", "mean"),
    "loss.ds_window_unit": ("ndc", "samples"),
    "loss.blurred_terms": ("all", "color"),
    "train.amp": ("auto", "bf16", "off"),
}


def checked_choice(key: str, value: str) -> str:
    """value if it is one of `key`'s CHOICES, else a ValueError that names them (a config built in code or read
    from a file is not checked as an override is, so the code that acts on a choice asks here)."""
    if value not in CHOICES[key]:
        raise ValueError(f"{key}={value!r}: choose one of {', '.join(CHOICES[key])}")
    return value


def _range(key: str) -> tuple[float, float] | None:
    return next((r for pattern, r in RANGES.items() if fnmatch.fnmatchcase(key, pattern)), None)


def _check_bounds(key: str, value) -> None:
    if isinstance(value, bool):
        return
    if isinstance(value, str):
        if key not in CHOICES:
            raise ValueError(f"{key!r} cannot be overridden")
        checked_choice(key, value)
        return
    lo_hi = _range(key)
    if lo_hi is None:
        raise ValueError(f"{key!r} cannot be overridden")
    lo, hi = lo_hi
    if not lo <= value <= hi:
        raise ValueError(f"{key}={value:g}: must be between {lo:g} and {hi:g}")


def describe(cfg: Config) -> list[tuple[str, Any, str]]:
    """(key, value, what an override may set it to) for every value of `cfg`, in the order of the dataclasses:
    what `bullettime config` prints for a preset."""
    rows = []

    def walk(obj, prefix: str) -> None:
        for f in fields(obj):
            key, value = f"{prefix}{f.name}", getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, key + ".")
            elif key == "preset":
                rows.append((key, value, "fixed: choose it with --preset"))
            elif isinstance(value, bool):
                rows.append((key, value, "true or false"))
            elif isinstance(value, str):
                rows.append((key, value, " | ".join(CHOICES.get(key, ())) or "fixed"))
            else:
                lo_hi = _range(key)
                shown = (lambda x: str(int(x))) if isinstance(value, int) else (lambda x: f"{x:g}")
                rows.append((key, value, f"{shown(lo_hi[0])} to {shown(lo_hi[1])}" if lo_hi else "fixed"))

    walk(cfg, "")
    return rows


def key_help(cfg: Config) -> dict[str, str]:
    """What each key of `cfg` means, for `bullettime config`: the comment beside its field in this module, else
    the comment lines just above it (the source comments are the one place it is written)."""
    out = {}

    def walk(obj, prefix: str) -> None:
        helps = _field_comments(type(obj))
        for f in fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, f"{prefix}{f.name}.")
            elif f.name in helps:
                out[prefix + f.name] = helps[f.name]

    walk(cfg, "")
    return out


def _field_comments(cls) -> dict[str, str]:
    import ast
    import inspect
    import io
    import textwrap
    import tokenize

    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except OSError:  # installed without its sources: no help, the keys still work
        return {}
    comments = {t.start[0]: (t.start[1], t.string.lstrip("#").strip())
                for t in tokenize.generate_tokens(io.StringIO(src).readline) if t.type == tokenize.COMMENT}
    lines = src.splitlines()
    helps = {}
    for node in ast.parse(src).body[0].body:
        if not isinstance(node, ast.AnnAssign):
            continue
        n = node.end_lineno
        if n in comments and comments[n][0] > len(lines[n - 1]) - len(lines[n - 1].lstrip()):  # beside the code
            helps[node.target.id] = comments[n][1]
            continue
        above, k = [], node.lineno - 1
        while k in comments and not lines[k - 1][:comments[k][0]].strip():  # whole-line comments right above
            above.insert(0, comments[k][1])
            k -= 1
        if above:
            helps[node.target.id] = " ".join(above)
    return helps


def _coerce(t, raw: str, key: str) -> Any:
    try:
        if t is bool:
            if raw.lower() in ("1", "true", "yes", "on"):
                return True
            if raw.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        value = t(raw)
    except ValueError:
        raise ValueError(f"{key}={raw!r}: expected a {t.__name__}") from None
    if t is float and not math.isfinite(value):  # nan / inf poison every weight they touch
        raise ValueError(f"{key}={raw!r}: must be a finite number")
    return value
