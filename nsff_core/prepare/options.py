"""What `prepare` can be asked to do: which frames, which camera model, which priors. Plain dataclasses with
nothing heavy imported, so the API and the command line derive their choices and defaults from them."""
from __future__ import annotations

import math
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


SUBJECT_STAGE = "subject"  # the stage a bad subject box fails in, and the scene's folder of its silhouettes
SUBJECT_SHEET = "sheet.jpg"  # in that folder: what was taken as the subject, for the studio to look at
SUBJECT_BOX_HINT = ("give TIME,X0,Y0,X1,Y1: seconds into the clip, then the box's top-left and bottom-right corners "
                    "as fractions of the frame's width and height, e.g. 1.5,0.3,0.2,0.7,0.95")


@dataclass(frozen=True)
class SubjectBox:
    """The studio's box around its subject: "TIME,X0,Y0,X1,Y1", the frame filmed nearest TIME seconds into the
    clip, the box's top-left (X0, Y0) and bottom-right (X1, Y1) corners as fractions of its width and height.

    Fractions, so the box holds at any working size."""

    time: float
    x0: float
    y0: float
    x1: float
    y1: float

    @staticmethod
    def parse(text: str) -> "SubjectBox":
        """ "TIME,X0,Y0,X1,Y1" -> a checked box; PrepareError says what is wrong."""
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) != 5 or not all(math.isfinite(v) for v in values):
            raise PrepareError(SUBJECT_STAGE, "bad_option", f"the subject box {text!r} is not five numbers",
                               SUBJECT_BOX_HINT)
        box = SubjectBox(*values)
        box.validate()
        return box

    def validate(self) -> None:
        corners = (self.x0, self.y0, self.x1, self.y1)
        if self.time < 0 or not all(0.0 <= c <= 1.0 for c in corners) or self.x1 <= self.x0 or self.y1 <= self.y0:
            raise PrepareError(SUBJECT_STAGE, "bad_option",
                               f"the subject box {self.time},{self.x0},{self.y0},{self.x1},{self.y1} is not a "
                               "time of at least 0 s and corners x0 < x1, y0 < y1 between 0 and 1",
                               SUBJECT_BOX_HINT)

    def pixels(self, width: int, height: int) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1) in pixels of a `width` x `height` frame, at least 2 px a side."""
        x0, y0 = int(self.x0 * width), int(self.y0 * height)
        return x0, y0, max(x0 + 2, int(round(self.x1 * width))), max(y0 + 2, int(round(self.y1 * height)))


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
    # the subject's silhouettes (`subject.segment`): the studio's box, else found where the cameras aim
    subject_box: SubjectBox | None = None
