"""Request and response models of the /v1 API (pydantic); what the OpenAPI docs at /docs show."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import AnyHttpUrl, BaseModel, ConfigDict, Field, model_validator

from nsff_core.config import RENDER_MODES, TRAINING_PRESETS
from nsff_core.prepare.options import CAMERA_MODELS, FrameSelection, PrepareOptions
from nsff_core.shots import SHOT_PRESETS, Shot
from worker.records import RENDER_STATES, SCENE_STATES

# the choices are nsff_core's own lists
ShotName = Literal[SHOT_PRESETS]
TrainPreset = Literal[tuple(TRAINING_PRESETS)]
RenderMode = Literal[RENDER_MODES]


class SceneOptions(BaseModel):
    """Query parameters of `POST /v1/scenes` (the body is the clip or the frames-plus-poses zip itself)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # inf would be stored as null

    name: str | None = Field(None, max_length=200, description="a label for your own use")
    fps: float | None = Field(None, gt=0, le=240, description="subsample the clip to this frame rate")
    start: float | None = Field(None, ge=0, description="first second of the clip to use")
    end: float | None = Field(None, gt=0, description="last second of the clip to use")
    max_frames: int | None = Field(None, ge=8, le=2000, description="keep at most this many frames, spread over "
                                   "the clip (default: without fps, every k-th frame, about 30)")
    height: int = Field(FrameSelection.height, ge=0, le=4320,
                        description="working height in pixels; 0 keeps the source size")
    camera_model: Literal[CAMERA_MODELS] = PrepareOptions.camera_model
    preset: TrainPreset | None = Field(None, description="training preset (default: the server's)")
    train_minutes: float | None = Field(None, gt=0, le=24 * 60, description="training wall time")
    train_steps: int | None = Field(None, ge=1, le=1_000_000, description="train this many steps instead")
    config: list[str] = Field(default_factory=list, max_length=50,
                              description="training config overrides KEY=VALUE, e.g. loss.dy=0.02 (repeatable)")
    webhook_url: AnyHttpUrl | None = Field(None, description="called (signed) on every state change")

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


class PresetSpec(BaseModel):
    """A camera path built from the scene's own cameras (see GET /v1/scenes/{id}/paths/{name})."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # inf would be stored as null

    name: ShotName = Shot.name
    frames: int = Field(Shot.frames, ge=1, le=2000, description="frames of the shot (replay: the captured frames)")
    fps: float = Field(Shot.fps, gt=0, le=240)
    time: float = Field(Shot.time, ge=0, le=1, description="the frozen moment (bullet, spiral) or the start (slowmo)")
    time_end: float | None = Field(None, ge=0, le=1, description="slowmo: the moment reached at the end")
    extend: float = Field(Shot.extend, ge=0, le=1, description="bullet, slowmo: how far the sweep goes past the "
                          "azimuths the clip saw, at each end, as a share of their range (0: only where it was seen)")
    width: int | None = Field(None, ge=16, le=4096, multiple_of=2,
                              description="default: the scene's working size (even: H.264 needs it)")
    height: int | None = Field(None, ge=16, le=4096, multiple_of=2)


class RenderRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # inf would be stored as null

    camera_path: dict[str, Any] | None = Field(
        None, description="a nerfstudio camera path (camera_to_world, fov, render_time per camera)")
    preset: PresetSpec | None = None
    mode: RenderMode = Field(RENDER_MODES[0], description="full, or the static / dynamic field alone, or depth")
    label: str | None = Field(None, max_length=100, description="a label for your own use, e.g. preview")
    samples: int | None = Field(None, ge=4, le=256, description="samples a ray (default: the trained run's own, "
                                "8 for rfct-fast): fewer renders a quicker preview, more a cleaner final shot")
    webhook_url: AnyHttpUrl | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if (self.camera_path is None) == (self.preset is None):
            raise ValueError("give exactly one of camera_path (nerfstudio JSON) or preset")
        return self


class Progress(BaseModel):
    fraction: float
    message: str
    eta_s: float | None = None
    updated_at: float | None = None


class ErrorInfo(BaseModel):
    code: str
    message: str


class ErrorDetail(ErrorInfo):
    field: str | None = None  # the request field at fault, where one is


class ErrorResponse(BaseModel):
    """Every 4xx and 5xx body."""

    error: ErrorDetail


class _ResourceView(BaseModel):
    """What scenes and renders both show: where they are, how far, what went wrong, where to go next."""

    id: str
    stage: str | None = None
    progress: Progress | None = None
    error: ErrorInfo | None = None
    last_attempt_error: str | None = Field(None, description="why the last attempt failed, while it is retried")
    webhook_url: str | None = None
    created_at: float
    updated_at: float
    links: dict[str, str]


class Quality(BaseModel):
    """How well the trained scene renders frames of the clip it never trained on (every 10th frame is held out
    of training on clips of 20 frames or more, the paper's 9:1 split)."""

    step: int
    psnr: float
    ssim: float
    lpips: float | str = Field(description='"unavailable" where the server has no LPIPS weights')
    psnr_moving: float | None = Field(description="PSNR inside the motion masks: the subject's pixels")
    frames: list[int] = Field(description="the held-out frames, as indices into the prepared scene's frames")
    names: list[str]


class SceneView(_ResourceView):
    name: str | None = None
    state: Literal[SCENE_STATES]
    options: dict[str, Any]
    input: dict[str, Any]
    prepare: dict[str, Any] | None = None
    train: dict[str, Any] | None = None
    quality: Quality | None = Field(None, description="scores of the held-out frames, once trained")


class RenderView(_ResourceView):
    scene_id: str
    state: Literal[RENDER_STATES]
    mode: str
    label: str | None = None
    samples: int | None = Field(None, description="samples a ray, when the request chose them")
    preset: dict[str, Any] | None = None
    frames: int | None = None
    result: dict[str, Any] | None = None


class SessionView(BaseModel):
    tenant: str
    key_name: str


class ScenePage(BaseModel):
    items: list[SceneView]
    next_cursor: str | None = Field(None, description="pass as `cursor` for the next (older) page")


class RenderPage(BaseModel):
    items: list[RenderView]
    next_cursor: str | None = None
