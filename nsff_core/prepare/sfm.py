"""Camera poses by pycolmap on CPU: SIFT, sequential or exhaustive matching, incremental mapping.

One shared camera (SIMPLE_RADIAL by default: the footage is one lens), moving regions masked out of
feature extraction, the largest model kept. Images are undistorted afterwards (see `undistort`).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from nsff_core.cameras import Intrinsics, opencv_to_opengl
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.frames import working_size
from nsff_core.prepare.options import CAMERA_MODELS

if TYPE_CHECKING:
    import pycolmap

STAGE = "poses"
MAPPING_TRIES = 3  # incremental mapping runs, while its largest model lacks frames
# COLMAP reads the frames at the clip's own size up to this height, never below the working size: SIFT on small
# working frames finds too few features (a 160x90 test clip prepared at 48 px high: 2-3 of 16 frames mapped, all 16
# at 90), and finer features place the cameras more precisely; above it extraction and matching cost more on a CPU
# for precision a working size of a few hundred pixels cannot show
SFM_MAX_HEIGHT = 720
# a radial distortion term is kept only where it lowers the mean reprojection error by more than this share: on
# distortion-free synthetic clips COLMAP's k1 came out 0.03-0.05 and traded against the focal length (4-7% off
# on a 100-degree arc), which turned every rotation by 0.19-0.25 degree
DISTORTION_GAIN = 0.05


@dataclass
class SfmResult:
    """Registered images by name: c2w OpenGL [4, 4]; the shared camera; the sparse points."""

    c2w: dict[str, np.ndarray]
    intrinsics: Intrinsics
    k1: float  # radial distortion (0 for pinhole models)
    points: np.ndarray  # [P, 3] world
    colors: np.ndarray  # [P, 3] uint8
    point_errors: np.ndarray  # [P] reprojection error in pixels
    observations: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # name -> (uv [n,2], idx [n])
    mean_reprojection_error: float = 0.0
    num_models: int = 1
    mapping_attempts: int = 1

    def scaled(self, width: int, height: int) -> "SfmResult":
        """The same reconstruction in the pixels of the frames resampled to `width` x `height`: the camera and
        the observations scaled (COLMAP's pixel centres sit at +0.5, so a pixel position scales as it is), the
        errors by the mean scale; k1 acts on normalised coordinates and is unchanged."""
        s = np.array([width / self.intrinsics.width, height / self.intrinsics.height])
        obs = {n: (uv * s, idx) for n, (uv, idx) in self.observations.items()}
        mean = float(s.mean())
        return replace(self, intrinsics=self.intrinsics.scaled(width, height), observations=obs,
                       point_errors=self.point_errors * mean, mean_reprojection_error=self.mean_reprojection_error * mean)


def sfm_size(source: tuple[int, int], working: tuple[int, int]) -> tuple[int, int]:
    """(w, h) of the frames COLMAP reads: the source's size brought down to `SFM_MAX_HEIGHT`, never below the
    working size (a source no larger than the working size is read at the working size)."""
    size = working_size(*source, SFM_MAX_HEIGHT)
    return size if size[1] > working[1] else working


def run_sfm(image_dir: Path, mask_dir: Path | None, workdir: Path, names: list[str], sequential: bool,
            camera_model: str = CAMERA_MODELS[0], progress=lambda frac, msg="": None) -> SfmResult:
    import pycolmap  # here, not at the top: scenes with known poses are prepared where COLMAP is not installed

    if camera_model not in CAMERA_MODELS:
        raise PrepareError(STAGE, "bad_option", f"camera model {camera_model} is not supported",
                           f"use one of {', '.join(CAMERA_MODELS)}")
    workdir.mkdir(parents=True, exist_ok=True)
    _log_to(workdir / "colmap-log-")
    db = workdir / "database.db"
    if db.exists():
        db.unlink()  # a database from an interrupted run would mix features of two runs
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if mask_dir is not None:
        reader.mask_path = mask_dir
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = -1
    extraction.use_gpu = False
    progress(0.0, "SIFT features")
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    progress(0.25, "matching")
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    if sequential:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = 10
        pairing.quadratic_overlap = True
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    progress(0.5, "incremental mapping")
    sparse = workdir / "sparse"
    sparse.mkdir(exist_ok=True)
    models: dict = {}
    report = _MappingProgress(progress, len(names))
    for seed in range(MAPPING_TRIES):  # noqa: B007 - the last seed is the number of attempts, less one
        # the mapper is not fully deterministic across threads: a clip it once split into several small
        # models (a test clip did, 4 of 16 frames in the largest), or whose one model left frames out (skate's
        # 12 frames at 144 px: 7 placed, three runs of three, when only splits were mapped again), is mapped
        # again from another start; a model that already holds every frame (skate: all 31, beside a stray
        # 4-frame model without points) is kept, not mapped twice more
        attempt = _map(db, image_dir, sparse / f"try{seed}", seed, report.start(seed))
        if _registered(attempt) > _registered(models):
            models = attempt
        if _registered(models) == len(names):
            break
    if not models:
        raise PrepareError(STAGE, "sfm_failed", "COLMAP could not build any model: no two frames matched "
                           "with enough parallax", "film with the camera moving around the subject (not only "
                           "turning), with textured static background, or give known poses")
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    best = sparse / "best"
    best.mkdir(exist_ok=True)
    rec.write(best)
    rec = _without_unneeded_distortion(rec, best)
    progress(1.0, f"{rec.num_reg_images()} of {len(names)} frames registered")
    return _result(rec, len(models), seed + 1)


def _without_unneeded_distortion(rec: pycolmap.Reconstruction, folder: Path) -> pycolmap.Reconstruction:
    """The model adjusted again with its radial term at 0, where that costs at most DISTORTION_GAIN of its mean
    reprojection error (else the model as it was). `folder` holds the model as written (a copy is read from it)."""
    import pycolmap

    cams = list(rec.cameras.values())
    if len(cams) != 1 or cams[0].model.name != "SIMPLE_RADIAL" or cams[0].params[3] == 0:
        return rec
    trial = pycolmap.Reconstruction()
    trial.read(folder)
    cam = next(iter(trial.cameras.values()))
    params = cam.params.copy()
    params[3] = 0.0
    cam.params = params
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_extra_params = False
    pycolmap.bundle_adjustment(trial, options)
    if trial.compute_mean_reprojection_error() > (1 + DISTORTION_GAIN) * rec.compute_mean_reprojection_error():
        return rec
    trial.write(folder)
    return trial


class _MappingProgress:
    """The mapper's callbacks as progress: the frames placed so far, of `total` (an initial pair, then one a
    callback); the fraction never goes back, not even when a second attempt starts over. An exception from
    `progress` (a canceled job) cannot unwind through COLMAP's C++: it is kept, the mapper is cancelled
    through its token, and `_map` raises it afterwards."""

    def __init__(self, progress, total: int):
        self.progress, self.total, self.fraction = progress, total, 0.5

    def start(self, attempt: int) -> "_MappingProgress":
        import pycolmap

        self.attempt, self.placed, self.error, self.token = attempt, 0, None, pycolmap.CancellationToken()
        return self

    def _say(self, placed: int) -> None:
        self.placed = min(placed, self.total)
        self.fraction = max(self.fraction, 0.5 + 0.5 * self.placed / self.total)
        try:
            again = f" (attempt {self.attempt + 1})" if self.attempt else ""
            self.progress(self.fraction, f"incremental mapping{again}: {self.placed} of {self.total} frames placed")
        except BaseException as e:  # noqa: BLE001 - re-raised by _map once the mapper has stopped
            self.error = e
            self.token.cancel()

    def initial_pair(self) -> None:
        self._say(2)

    def next_image(self) -> None:
        self._say(self.placed + 1)


def _map(db: Path, image_dir: Path, out: Path, seed: int, report: _MappingProgress) -> dict:
    import pycolmap

    out.mkdir(parents=True, exist_ok=True)
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = 3
    options.random_seed = seed  # reproducible reconstructions, as far as the threads allow
    options.mapper.random_seed = seed
    options.triangulation.random_seed = seed
    try:
        models = pycolmap.incremental_mapping(db, image_dir, out, options=options,
                                              initial_image_pair_callback=report.initial_pair,
                                              next_image_callback=report.next_image, cancellation_token=report.token)
    except InterruptedError:  # what a cancelled token raises: the callback's own exception is the reason
        if report.error is None:
            raise
        raise report.error from None
    if report.error is not None:
        raise report.error
    return models


def _registered(models: dict) -> int:
    return max((r.num_reg_images() for r in models.values()), default=0)


def _log_to(path: Path) -> None:
    """COLMAP's (glog) chatter goes to a file in the workspace; only errors reach the terminal."""
    import pycolmap

    lg = pycolmap.logging
    lg.logtostderr = False
    lg.alsologtostderr = False
    lg.stderrthreshold = int(lg.Level.ERROR.value) if hasattr(lg.Level.ERROR, "value") else 2
    lg.set_log_destination(lg.INFO, str(path))


def _result(rec: pycolmap.Reconstruction, num_models: int, attempts: int) -> SfmResult:
    cams = list(rec.cameras.values())
    cam = cams[0]
    params = list(cam.params)
    model = cam.model.name
    if model == "SIMPLE_RADIAL":
        f, cx, cy, k1 = params
        intr, k = Intrinsics(f, f, cx, cy, cam.width, cam.height), k1
    elif model == "SIMPLE_PINHOLE":
        f, cx, cy = params
        intr, k = Intrinsics(f, f, cx, cy, cam.width, cam.height), 0.0
    else:
        fx, fy, cx, cy = params[:4]
        intr, k = Intrinsics(fx, fy, cx, cy, cam.width, cam.height), 0.0
    ids = sorted(rec.points3D.keys())
    index = {pid: n for n, pid in enumerate(ids)}
    pts = np.array([rec.points3D[p].xyz for p in ids]).reshape(-1, 3)
    cols = np.array([rec.points3D[p].color for p in ids], dtype=np.uint8).reshape(-1, 3)
    errs = np.array([rec.points3D[p].error for p in ids]).reshape(-1)
    c2w, obs = {}, {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        w2c = np.eye(4)
        w2c[:3] = img.cam_from_world().matrix()
        c2w[img.name] = opencv_to_opengl(np.linalg.inv(w2c))
        p2d = [(p.xy, index[p.point3D_id]) for p in img.points2D if p.has_point3D()]
        uv = np.array([xy for xy, _ in p2d]).reshape(-1, 2)
        obs[img.name] = (uv, np.array([i for _, i in p2d], dtype=np.int64))
    return SfmResult(c2w, intr, k, pts, cols, errs, obs, float(rec.compute_mean_reprojection_error()), num_models,
                     attempts)


def undistort_maps(intr: Intrinsics, k1: float):
    """Remap tables turning SIMPLE_RADIAL images into pinhole ones with the same K and size."""
    K = intr.matrix()
    dist = np.array([k1, 0.0, 0.0, 0.0])
    return cv2.initUndistortRectifyMap(K, dist, None, K, (intr.width, intr.height), cv2.CV_32FC1)


def undistort_points(uv: np.ndarray, intr: Intrinsics, k1: float) -> np.ndarray:
    """Distorted pixel coordinates [n, 2] -> where they land in the undistorted (pinhole) image."""
    if k1 == 0 or len(uv) == 0:
        return uv
    K = intr.matrix()
    und = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), K, np.array([k1, 0, 0, 0]), P=K)
    return und.reshape(-1, 2)
