"""Request and response models of the /v1 API (pydantic); what the OpenAPI docs at /docs show."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import AnyHttpUrl, BaseModel, ConfigDict, Field, model_validator

from worker.records import RENDER_STATES, SCENE_STATES
from worker.specs import RenderSpec, SceneSpec


class SceneOptions(SceneSpec):
    """Query parameters of `POST /v1/scenes` (the body is the clip or the frames-plus-poses zip itself): the
    scene's options, which its record keeps (`spec`), and its label and webhook."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(None, max_length=200, description="a label for your own use")
    webhook_url: AnyHttpUrl | None = Field(None, description="called (signed) on every state change")

    def spec(self) -> SceneSpec:
        return SceneSpec.model_validate(self.model_dump(include=set(SceneSpec.model_fields)))


class RenderRequest(RenderSpec):
    model_config = ConfigDict(extra="forbid")

    camera_path: dict[str, Any] | None = Field(
        None, description="a nerfstudio camera path (camera_to_world, fov, render_time per camera)")
    webhook_url: AnyHttpUrl | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if (self.camera_path is None) == (self.preset is None):
            raise ValueError("give exactly one of camera_path (nerfstudio JSON) or preset")
        return self

    def spec(self) -> RenderSpec:
        return RenderSpec.model_validate(self.model_dump(include=set(RenderSpec.model_fields)))


class Progress(BaseModel):
    fraction: float = Field(description="a scene's: once from upload to ready over all its stages")
    message: str
    step: str | None = Field(None, description="the step running, in words (e.g. training, textures, scoring)")
    eta_s: float | None = Field(None, description="seconds left in the step running")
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
    textured: bool = Field(False, description="the figures are the textured render's (colours drawn from the "
                           "clip's other frames), as every render is by default")
    renderer: str | None = Field(None, description="what drew the textured render scored: the shots' own renderer "
                                 "(rasterised, unless the scene was scored before it was the shots')")
    field_only: dict[str, Any] | None = Field(None, description="the same figures for the fields' own colours")
    subject_sweep: dict[str, Any] | None = Field(
        None, description="how solid the moving subject is along a frozen bullet sweep (the held-out frames score "
        "captured views only): views, coverage (the share where it is drawn whole), opacity, and a warning when "
        "it is not; null without a moving subject")


class SceneView(_ResourceView):
    name: str | None = None
    state: Literal[SCENE_STATES]
    options: dict[str, Any]
    input: dict[str, Any]
    prepare: dict[str, Any] | None = None
    train: dict[str, Any] | None = None
    quality: Quality | None = Field(None, description="scores of the held-out frames, once trained")
    render_overhead_s: float | None = Field(
        None, description="the seconds the scene's latest render spent besides its frames (starting, packing, "
        "storing): with train.render_s_per_megapixel, what a render's estimate adds up")


class RenderView(_ResourceView):
    scene_id: str
    state: Literal[RENDER_STATES]
    mode: str
    label: str | None = None
    samples: int | None = Field(None, description="samples a ray, when the request chose them")
    textured: bool = Field(True, description="colours drawn from the clip's frames (false: the fields' own)")
    renderer: str | None = Field(None, description="rasterised or ray-marched: how a textured shot is drawn")
    size: str | None = Field(None, description="working or source, when the request chose a named size")
    preset: dict[str, Any] | None = None
    frames: int | None = None
    result: dict[str, Any] | None = None


class SessionView(BaseModel):
    tenant: str
    key_name: str


class UsageView(BaseModel):
    stored_bytes: int = Field(description="what your scenes and renders keep in storage: uploads, prepared scenes, "
                              "runs, shots (a stage's files are counted when it ends)")
    quota_bytes: int | None = Field(description="the most they may keep; a new upload past it is refused (413) "
                                    "until you delete scenes. null: no quota")
    active_jobs: int = Field(description="the slots of max_active_jobs you hold: your scenes and renders queued or "
                             "running, and your uploads and render requests under way")
    requests_under_way: int = Field(description="of active_jobs, the uploads and render requests still arriving")
    max_active_jobs: int


class ScenePage(BaseModel):
    items: list[SceneView]
    next_cursor: str | None = Field(None, description="pass as `cursor` for the next (older) page")


class RenderPage(BaseModel):
    items: list[RenderView]
    next_cursor: str | None = None
