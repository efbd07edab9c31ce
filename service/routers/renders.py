"""/v1/scenes/{id}/renders and /v1/renders: queue renders of a trained scene, poll, download the results."""
from __future__ import annotations

from typing import Annotated

from fastapi import Header, Path, Query, Request, Response
from fastapi.responses import FileResponse

from service import renders
from service.deps import CallerDep, CtxDep
from service.downloads import stored_file
from service.openapi import errors
from service.routers import ReadRouter
from service.schemas import RenderPage, RenderRequest, RenderView

router = ReadRouter(tags=["renders"])
RenderId = Annotated[str, Path(description="a render id, rnd_...")]
IdemKey = Annotated[str | None, Header(alias="Idempotency-Key", description="repeat a create safely")]


@router.post("/v1/scenes/{scene_id}/renders", status_code=202, response_model=RenderView,
             summary="render a camera path or a preset (queued until the scene is trained)",
             responses={200: {"description": "an Idempotency-Key replay: the render created before"}})
def create_render(scene_id: str, req: RenderRequest, response: Response, ctx: CtxDep, caller: CallerDep,
                  idempotency_key: IdemKey = None):
    rec, created = renders.create(ctx, caller, scene_id, req, idempotency_key)
    response.status_code = 202 if created else 200
    response.headers["Location"] = f"/v1/renders/{rec['id']}"
    return renders.view(rec)


@router.get("/v1/scenes/{scene_id}/renders", response_model=RenderPage, summary="a scene's renders, newest first")
def list_renders(scene_id: str, ctx: CtxDep, caller: CallerDep, limit: Annotated[int, Query(ge=1, le=100)] = 20,
                 cursor: str | None = None):
    items, nxt = renders.page(ctx, caller, scene_id, limit, cursor)
    return {"items": [renders.view(r) for r in items], "next_cursor": nxt}


@router.get("/v1/renders/{render_id}", response_model=RenderView)
async def get_render(render_id: RenderId, ctx: CtxDep, caller: CallerDep):
    return renders.view(renders.get(ctx, caller, render_id))


@router.post("/v1/renders/{render_id}/cancel", response_model=RenderView, responses=errors(409))
def cancel_render(render_id: RenderId, ctx: CtxDep, caller: CallerDep):
    return renders.view(renders.cancel(ctx, caller, render_id))


@router.delete("/v1/renders/{render_id}", status_code=204)
def delete_render(render_id: RenderId, ctx: CtxDep, caller: CallerDep):
    renders.delete(ctx, caller, render_id)
    return Response(status_code=204)


@router.get("/v1/renders/{render_id}/video.mp4", response_class=FileResponse, summary="H.264 mp4 (Range requests)",
            responses=errors(409))
def get_video(render_id: RenderId, request: Request, ctx: CtxDep, caller: CallerDep):
    return stored_file(ctx.storage, renders.result_file(ctx, caller, render_id, "video.mp4"), request, "video/mp4")


@router.get("/v1/renders/{render_id}/frames.zip", response_class=FileResponse, summary="every frame as PNG, zipped",
            responses=errors(409))
def get_frames_zip(render_id: RenderId, request: Request, ctx: CtxDep, caller: CallerDep):
    return stored_file(ctx.storage, renders.result_file(ctx, caller, render_id, "frames.zip"), request,
                       "application/zip", filename=f"{render_id}-frames.zip")


@router.get("/v1/renders/{render_id}/frames/{index}.png", response_class=FileResponse, summary="one frame",
            responses=errors(409))
def get_frame(render_id: RenderId, index: int, request: Request, ctx: CtxDep, caller: CallerDep):
    return stored_file(ctx.storage, renders.frame_file(ctx, caller, render_id, index), request, "image/png")
