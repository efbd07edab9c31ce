"""/v1/scenes: upload a clip (or frames plus poses), poll it, its cameras, preset paths and preview."""
from __future__ import annotations

from typing import Annotated

from fastapi import Header, Path, Query, Request, Response
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from service import scenes
from service.body_limit import declared_length
from service.deps import CallerDep, CtxDep
from service.downloads import stored_file, stored_files
from service.openapi import errors
from service.resources import capacity_slot, is_replay
from service.routers import ReadRouter
from service.schemas import SceneOptions, ScenePage, SceneView
from service.uploads import receive
from worker.specs import PresetSpec, ShotName

UPLOAD_PATH = "/v1/scenes"  # POST: the clip itself is the body
router = ReadRouter(prefix=UPLOAD_PATH, tags=["scenes"])
SceneId = Annotated[str, Path(description="a scene id, scn_...")]
IdemKey = Annotated[str | None, Header(alias="Idempotency-Key", description="repeat a create safely")]

UPLOAD_BODY = {"requestBody": {"required": True, "description": "the clip itself (mp4, mov, mkv, webm, avi), or a "
               "zip of frames with transforms.json or poses_bounds.npy", "content": {
                   "video/mp4": {"schema": {"type": "string", "format": "binary"}},
                   "application/zip": {"schema": {"type": "string", "format": "binary"}},
                   "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}}


@router.post("", status_code=202, response_model=SceneView, openapi_extra=UPLOAD_BODY,
             summary="upload a clip: queues prepare, then training",
             responses={200: {"description": "an Idempotency-Key replay: the scene created before"}} | errors(507))
async def create_scene(request: Request, response: Response, ctx: CtxDep, caller: CallerDep,
                       options: Annotated[SceneOptions, Query()], idempotency_key: IdemKey = None):
    train_config = await run_in_threadpool(scenes.check_options, ctx, options)  # all before receiving gigabytes
    scenes.check_room(ctx, caller, declared_length(request.scope))
    with capacity_slot(ctx, caller, needed=not is_replay(ctx, caller, idempotency_key)) as slot:
        upload = await receive(request, ctx.storage.temp_path(".upload"), ctx.settings.max_upload_bytes)
        # off the event loop: with a bucket, storing the upload is a multipart upload of it
        rec, created = await run_in_threadpool(scenes.create, ctx, caller, options, train_config, upload,
                                               idempotency_key, slot)
    response.status_code = 202 if created else 200
    response.headers["Location"] = f"/v1/scenes/{rec['id']}"
    return scenes.view(rec)


@router.get("", response_model=ScenePage, summary="your scenes, newest first")
def list_scenes(ctx: CtxDep, caller: CallerDep, limit: Annotated[int, Query(ge=1, le=100)] = 20,
                cursor: str | None = None):
    items, nxt = scenes.page(ctx, caller, limit, cursor)
    return {"items": [scenes.view(r) for r in items], "next_cursor": nxt}


@router.get("/{scene_id}", response_model=SceneView, summary="state, stage, progress with ETA, error")
async def get_scene(scene_id: SceneId, ctx: CtxDep, caller: CallerDep):
    return scenes.view(scenes.get(ctx, caller, scene_id))


@router.post("/{scene_id}/cancel", response_model=SceneView, summary="stop preparing or training",
             responses=errors(409))
def cancel_scene(scene_id: SceneId, ctx: CtxDep, caller: CallerDep):
    return scenes.view(scenes.cancel(ctx, caller, scene_id))


@router.delete("/{scene_id}", status_code=204, summary="delete the scene, its renders and all their files")
def delete_scene(scene_id: SceneId, ctx: CtxDep, caller: CallerDep):
    scenes.delete(ctx, caller, scene_id)
    return Response(status_code=204)


@router.get("/{scene_id}/cameras", summary="the scene's cameras (transforms.json), to design a path in a DCC tool",
            responses=errors(409))
def get_cameras(scene_id: SceneId, request: Request, ctx: CtxDep, caller: CallerDep):
    return stored_file(ctx.storage, scenes.transforms_file(ctx, caller, scene_id), request, "application/json")


@router.get("/{scene_id}/points.ply", summary="the static 3D points (binary PLY, the cameras' frame)",
            response_class=FileResponse, responses=errors(409))
def get_points(scene_id: SceneId, request: Request, ctx: CtxDep, caller: CallerDep):
    return stored_file(ctx.storage, scenes.points_file(ctx, caller, scene_id), request, "application/octet-stream")


@router.get("/{scene_id}/paths/{name}", summary="a preset camera path (nerfstudio JSON) built from the cameras",
            responses=errors(409))
def get_preset_path(scene_id: SceneId, name: ShotName, ctx: CtxDep, caller: CallerDep,
                    spec: Annotated[PresetSpec, Query()]):
    return scenes.preset_path(ctx, caller, scene_id, spec.model_copy(update={"name": name}))


MOMENT_TYPE = "application/vnd.bullettime.moment"
MOMENT_RESPONSE = {200: {"description": "the frozen moment's coloured points: blocks back to back, the static layer "
                         "then the moving subject's (each: b'BTM1', u8 layer, 3 zero bytes, u32 count N, f32 origin[3], "
                         "f32 step[3], f32 time; i16 positions [N, 3] with world = origin + step * (q + 32768); u8 "
                         "sRGB colours [N, 3]; each part zero-padded to 4 bytes), in the cameras' frame; headers "
                         "X-Moment-Time (the baked moment's time) and X-Moment-Points",
                         "content": {MOMENT_TYPE: {"schema": {"type": "string", "format": "binary"}}}}}


@router.get("/{scene_id}/moment", summary="the scene frozen at a moment, as coloured 3D points, for a shot designer",
            response_class=Response, responses=MOMENT_RESPONSE)
def get_moment(scene_id: SceneId, request: Request, ctx: CtxDep, caller: CallerDep,
               time: Annotated[float, Query(ge=0, le=1, description="0 the start of the clip, 1 its end; the "
                                            "nearest baked moment is sent (the frames' times and 3 between each "
                                            "two)")] = 0.5):
    m = scenes.moment(ctx, caller, scene_id, time)
    return stored_files(ctx.storage, m.keys, m.sizes, request, MOMENT_TYPE, headers={
        "X-Moment-Time": f"{m.time:.6f}", "X-Moment-Points": str(m.points),
        "Cache-Control": "private, max-age=3600"})  # a ready run's moments never change


LIVE_TYPE = "application/vnd.bullettime.live"
LIVE_RESPONSE = {200: {"description": "every source frame's block back to back, in live.json's order (each: b'BTL1', "
                       "u32 width W, u32 height H, u32 flags (1: a subject), u32 PNG bytes J; f16 view-axis depth "
                       "[H, W]; the static and moving meshes' kept grid triangles as bits; with a subject its box, "
                       "placed depth, alpha, label and kept triangles; the frame's PNG; each part zero-padded to 4 "
                       "bytes), in the cameras' frame", "content": {LIVE_TYPE: {"schema": {"type": "string",
                                                                                             "format": "binary"}}}}}


@router.get("/{scene_id}/live.json", summary="the live view's index: the frames' cameras, times and blocks' sizes",
            responses=errors(404))
def get_live_index(scene_id: SceneId, ctx: CtxDep, caller: CallerDep):
    live = scenes.live(ctx, caller, scene_id)
    return live.index | {"links": {"frames": f"{UPLOAD_PATH}/{scene_id}/live.bin"}}


@router.get("/{scene_id}/live.bin", summary="the scene's baked geometry and frames, for the designer's live view",
            response_class=Response, responses=LIVE_RESPONSE | errors(404))
def get_live_frames(scene_id: SceneId, request: Request, ctx: CtxDep, caller: CallerDep):
    live = scenes.live(ctx, caller, scene_id)
    return stored_files(ctx.storage, live.keys, live.sizes, request, LIVE_TYPE,
                        headers={"Cache-Control": "private, max-age=3600"})  # a ready run's never change


@router.get("/{scene_id}/subject.jpg", summary="what prepare took as the subject: six frames, its silhouette tinted",
            response_class=FileResponse, responses=errors(404, 409))
def get_subject(scene_id: SceneId, request: Request, ctx: CtxDep, caller: CallerDep):
    return stored_file(ctx.storage, scenes.subject_sheet(ctx, caller, scene_id), request, "image/jpeg",
                       headers={"Cache-Control": "private, max-age=3600"})


@router.get("/{scene_id}/preview.png", summary="the latest training preview", response_class=FileResponse)
def get_preview(scene_id: SceneId, request: Request, ctx: CtxDep, caller: CallerDep):
    return stored_file(ctx.storage, scenes.preview_file(ctx, caller, scene_id), request, "image/png",
                       headers={"Cache-Control": "no-store"})
