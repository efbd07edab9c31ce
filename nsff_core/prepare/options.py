"""What `prepare` can be asked to do: which frames, which camera model, which priors. Plain dataclasses with
nothing heavy imported, so the API and the command line derive their choices and defaults from them."""
from __future__ import annotations

from dataclasses import dataclass, field

from nsff_core.prepare.errors import PrepareError

CAMERA_MODELS = ("SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE")  # COLMAP's names; the first is the default
FRAMES_STAGE = "frames"  # the stage a bad frame selection fails in
TARGET_FRAMES = 30
DEPTH_AUTO, DEPTH_NONE = "auto", "none"  # PrepareOptions.depth_model: the store's best model, or none


@dataclass(frozen=True)
class FrameSelection:
    """Which frames to keep: seconds for start/end, a target rate, a cap, and the working height."""

    fps: float | None = None
    start: float | None = None
    end: float | None = None
    max_frames: int | None = None
    height: int | None = 288  # None keeps the source size
    # without fps or max_frames, every k-th frame with k = round(frames in range / target_frames): NSFF's
    # authors train 20-50 frames (about 30); a 7 s phone clip's 141 frames spread a training budget over a
    # tenth of an epoch. An even stride keeps the time step between neighbours, which the scene flow assumes.
    # None keeps every frame.
    target_frames: int | None = TARGET_FRAMES

    def validate(self) -> None:
        for name in ("fps", "max_frames", "height", "target_frames"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise PrepareError(FRAMES_STAGE, "bad_option",
                                   f"--{name.replace('_', '-')} must be positive, got {v}",
                                   "pass a positive value or leave the option out")
        if self.start is not None and self.end is not None and self.end <= self.start:
            raise PrepareError(FRAMES_STAGE, "bad_option",
                               f"--end ({self.end}s) is not after --start ({self.start}s)",
                               "choose an end time later than the start time")


@dataclass(frozen=True)
class PrepareOptions:
    selection: FrameSelection = field(default_factory=FrameSelection)
    camera_model: str = CAMERA_MODELS[0]  # one lens: radial distortion fitted
    matching: str = "auto"  # auto: exhaustive up to `exhaustive_max` frames, else sequential
    exhaustive_max: int = 100
    flow_weights: str | None = None
    # the monocular depth model of the depth prior: "auto" the best in the local model store (`depth_models`; the
    # SfM points when the store has none), "none" the SfM points, else a model's name in the store or its path
    depth_model: str = DEPTH_AUTO
    epipolar_px: float = 1.0  # design note: epipolar distance above 1 px is motion
    residual_px: float = 1.5  # rigid-flow residual threshold: residual_px + residual_rel * |rigid flow|
    residual_rel: float = 0.25
    mask_dilate_px: int = 4
    min_frames: int = 8
    min_registered: float = 0.6  # fail when COLMAP registers less than this fraction of the frames
    min_camera_motion_px: float = 1.0
    force: bool = False  # replace an existing, non-empty output folder
