"""What a studio asked of a scene or a render, typed: the service validates a request into these and stores
them in the resource's record, a worker reads them back. Each option's default and bounds are written here
once (the API's request models extend these; torch-free, so the service may import it).
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from nsff_core.camera_paths import MAX_FPS, MIN_FPS
from nsff_core.config import RENDER_MODES, RENDERERS, TRAINING_PRESETS
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.options import CAMERA_MODELS, FrameSelection, PrepareOptions, SubjectBox
from nsff_core.shots import MAX_SOURCE_SIDE, OUTPUT_SIZES, SHOT_PRESETS, Shot

# the choices are nsff_core's own lists
ShotName = Literal[SHOT_PRESETS]
TrainPreset = Literal[tuple(TRAINING_PRESETS)]
RenderMode = Literal[RENDER_MODES]
# a generous per-step bound on a CPU, for the train stage's time limit when a scene trains a number of steps
SECONDS_PER_STEP_BOUND = 3.0

# inf would be stored as null; keys a record gained in a later version are not this version's business
_RECORD = ConfigDict(extra="ignore", allow_inf_nan=False)


class SceneSpec(BaseModel):
    """A scene's options (its record's `options`): which frames of the clip, at what size, and how it trains."""

    model_config = _RECORD

    fps: float | None = Field(None, gt=0, le=MAX_FPS, description="subsample the clip to this frame rate")
    start: float | None = Field(None, ge=0, description="first second of the clip to use")
    end: float | None = Field(None, gt=0, description="last second of the clip to use")
    max_frames: int | None = Field(None, ge=8, le=2000, description="keep at most this many frames, spread over "
                                   "the clip (default: without fps, every k-th frame, about 30)")
    height: int = Field(FrameSelection.height, ge=0, le=4320,
                        description="working height in pixels; 0 keeps the source size")
    camera_model: Literal[CAMERA_MODELS] = PrepareOptions.camera_model
    subject_box: str | None = Field(None, max_length=200, examples=["1.5,0.3,0.2,0.7,0.95"],
                                    description=SubjectBox.__doc__.split("\n\n")[0].replace("\n", " ").replace(
                                        "    ", "") + " Without it the subject is found where the cameras aim, if "
                                    "they circle it.")
    preset: TrainPreset | None = Field(None, description="training preset (default: the server's)")
    train_minutes: float | None = Field(None, gt=0, le=24 * 60, description="training wall time")
    train_steps: int | None = Field(None, ge=1, le=1_000_000, description="train this many steps instead")
    config: list[str] = Field(default_factory=list, max_length=50,
                              description="training config overrides KEY=VALUE, e.g. loss.dy=0.02 (repeatable)")

    @field_validator("subject_box")
    @classmethod
    def _box(cls, v: str | None) -> str | None:
        if v is not None:
            try:
                SubjectBox.parse(v)
            except PrepareError as e:
                raise ValueError(f"{e.cause} -- {e.hint}") from None
        return v

    @model_validator(mode="after")
    def _check(self):
        if self.start is not None and self.end is not None and self.end <= self.start:
            raise ValueError(f"end ({self.end}) must come after start ({self.start})")
        if self.train_minutes is not None and self.train_steps is not None:
            raise ValueError("give train_minutes or train_steps, not both")
        for kv in self.config:
            if "=" not in kv:
                raise ValueError(f"config entries are KEY=VALUE, got {kv!r}")
        return self

    def prepare_options(self) -> PrepareOptions:
        """nsff_core's options for preparing the clip; `force`: a retried attempt's leftovers are redone."""
        return PrepareOptions(selection=FrameSelection(fps=self.fps, start=self.start, end=self.end,
                                                       max_frames=self.max_frames, height=self.height or None),
                              camera_model=self.camera_model,
                              subject_box=SubjectBox.parse(self.subject_box) if self.subject_box else None, force=True)

    def training_length(self, default_minutes: float) -> tuple[int | None, float | None]:
        """(steps, minutes): a number of steps when one was asked, else a wall time (the server's default)."""
        if self.train_steps:
            return self.train_steps, None
        return None, self.train_minutes or default_minutes

    def train_budget_s(self, default_minutes: float) -> float:
        """How long the train stage may run before it counts as hung."""
        steps, minutes = self.training_length(default_minutes)
        return SECONDS_PER_STEP_BOUND * steps if steps else 60.0 * minutes


class PresetSpec(BaseModel):
    """A camera path built from the scene's own cameras (see GET /v1/scenes/{id}/paths/{name}): `shots.Shot`
    with the bounds a request may give it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: ShotName = Shot.name
    frames: int = Field(Shot.frames, ge=1, le=2000, description="frames of the shot (replay: the captured frames)")
    fps: float = Field(Shot.fps, ge=MIN_FPS, le=MAX_FPS)
    time: float = Field(Shot.time, ge=0, le=1, description="the frozen moment (bullet, spiral) or the start (slowmo)")
    time_end: float | None = Field(None, ge=0, le=1, description="slowmo: the moment reached at the end")
    extend: float = Field(Shot.extend, ge=0, le=1, description="bullet, slowmo: how far the sweep goes past the "
                          "azimuths the clip saw, at each end, as a share of their range (0: only where it was seen)")
    width: int | None = Field(None, ge=16, le=4096, multiple_of=2,
                              description="default: the scene's working size (even: H.264 needs it)")
    height: int | None = Field(None, ge=16, le=4096, multiple_of=2)

    def shot(self) -> Shot:
        return Shot(**self.model_dump())


class RenderSpec(BaseModel):
    """What a render shows (the record's `mode`, `label`, `samples`, `preset`): its camera path is the preset's,
    or, without one, the posted path stored beside the render."""

    model_config = _RECORD

    preset: PresetSpec | None = None
    mode: RenderMode = Field(RENDER_MODES[0], description="full, or the static / dynamic field alone, or depth")
    label: str | None = Field(None, max_length=100, description="a label for your own use, e.g. preview")
    samples: int | None = Field(None, ge=4, le=256, description="samples a ray (default: the trained run's own, "
                                "8 for rfct-fast): fewer renders a quicker preview, more a cleaner final shot")
    textured: bool = Field(True, description="draw each surface's colour from the clip's frames where they see it "
                           "(sharp); false: the trained fields' colours only (softer)")
    renderer: Literal[RENDERERS] = Field(
        RENDERERS[0], description="how a textured shot is drawn: rasterised from the run's baked geometry (its "
        "frames' depth maps, the moving subject drawn from its own frames; 20-30x faster) or ray-marched through "
        "the trained fields (the reference). The static and dynamic modes and field-only shots are always "
        "ray-marched")
    size: Literal[OUTPUT_SIZES] | None = Field(
        None, description=f"source: the clip's own size (at most {MAX_SOURCE_SIDE} px on its long side), textured from its "
        "full-size frames; working: the scene's working size (quicker: the render time grows with the pixels). "
        "Default: source for a preset without width and height; a preset's width and height, or a posted camera "
        "path's render_width and render_height, where given")

    def frames(self) -> int | None:
        """How many frames the preset makes (None: a replay has as many as the scene, unknown here)."""
        return None if self.preset is None or self.preset.name == "replay" else self.preset.frames
