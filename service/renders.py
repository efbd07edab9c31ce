"""What the render endpoints do: validate a camera path (or preset), queue the render behind its scene's
training, read, cancel, delete, and find the result files."""
from __future__ import annotations

import json

from service.deps import Caller, Context
from service.downloads import Stored
from service.errors import ApiError
from service.resources import (
    capacity_slot,
    check_webhook,
    creating,
    fingerprint,
    idempotent,
    mark_canceled,
    owned,
    parse_cursor,
    public,
)
from service.schemas import RenderRequest
from worker import queue
from worker.records import ACTIVE, new_id
from worker.storage import render_key


def _validated_path(ctx: Context, d: dict):
    """The posted nerfstudio camera path as a CameraPath; 422 naming the field that is wrong."""
    from nsff_core.camera_paths import CameraPathError, parse_camera_path

    s = ctx.settings
    cameras = d.get("camera_path")
    n = len(cameras) if isinstance(cameras, list) else 0
    if n > s.max_render_frames:  # counted before any camera is parsed
        raise ApiError(422, "invalid_camera_path", f"camera_path.camera_path: {n} cameras is over this "
                       f"server's limit of {s.max_render_frames} frames per render; split the shot",
                       field="camera_path.camera_path")
    try:
        cp = parse_camera_path(d)
    except CameraPathError as e:
        field = "camera_path" + (f".{e.field}" if e.field else "")
        raise ApiError(422, "invalid_camera_path", f"{field}: {e.message}", field=field) from None
    if cp.width * cp.height > s.max_render_pixels:
        raise ApiError(422, "invalid_camera_path", f"camera_path.render_width: {cp.width}x{cp.height} is over "
                       f"this server's limit of {s.max_render_pixels} pixels a frame", field="camera_path.render_width")
    return cp


def _check_scene(scene: dict) -> None:
    if scene["state"] == "failed":
        err = scene.get("error") or {}
        raise ApiError(409, "scene_failed", f"scene {scene['id']} failed ({err.get('code')}: {err.get('message')}); "
                       "it cannot be rendered: fix the input and create a new scene")
    if scene["state"] == "canceled":
        raise ApiError(409, "scene_canceled", f"scene {scene['id']} was canceled; it cannot be rendered: create "
                       "a new scene")


def create(ctx: Context, caller: Caller, sid: str, req: RenderRequest, idem_key: str | None) -> tuple[dict, bool]:
    """(record, created): a render queued now when the scene is trained, else when its training ends."""
    scene = owned(ctx, caller, "scene", sid)
    fp = fingerprint("render", sid, req.model_dump(mode="json"))
    earlier = idempotent(ctx, caller, idem_key, fp, "render")
    if earlier is not None:
        return earlier, False
    rid = new_id("render")

    def undo():
        ctx.records.claim_waiting(sid, rid)
        ctx.records.delete("render", rid)
        ctx.storage.delete_render(rid)

    with creating(ctx, caller, idem_key, fp, rid, undo):
        _check_scene(scene)
        check_webhook(ctx, req.webhook_url)
        cp = _validated_path(ctx, req.camera_path) if req.camera_path is not None else None
        spec = req.spec()
        shot = spec.preset
        if shot and (shot.width or 1) * (shot.height or 1) > ctx.settings.max_render_pixels:
            raise ApiError(422, "invalid_request", f"preset.width: {shot.width}x{shot.height} is over this "
                           f"server's limit of {ctx.settings.max_render_pixels} pixels a frame", field="preset.width")
        source = (scene.get("prepare") or {}).get("source_size")
        if spec.size == "source" and source and source[0] * source[1] > ctx.settings.max_render_pixels:
            raise ApiError(422, "invalid_request", f"size: the clip's own size {source[0]}x{source[1]} is over this "
                           f"server's limit of {ctx.settings.max_render_pixels} pixels a frame; ask for width and "
                           "height within it", field="size")
        with capacity_slot(ctx, caller) as slot:
            if cp is not None:
                ctx.storage.put_bytes(f"{render_key(rid)}/camera_path.json", json.dumps(cp.to_json()).encode())
            waiting = scene["state"] != "ready"
            ctx.records.create("render", spec.model_dump(mode="json") | {
                "id": rid, "tenant": caller.tenant, "scene_id": sid, "state": "queued",
                "stage": "waiting_for_training" if waiting else "render",
                "frames": len(cp) if cp is not None else spec.frames(),
                "webhook_url": str(req.webhook_url) if req.webhook_url else None,
                "progress": {"fraction": 0.0, "eta_s": None, "message": "waiting for the scene's training" if waiting
                             else "queued: waiting for a free render worker"}}, slot=slot)
        # park it on the scene first, then look: whoever takes it off (we or the train job) enqueues it
        ctx.records.add_waiting(sid, rid)
        now = ctx.records.get("scene", sid)
        if now is None or now["state"] in ("failed", "canceled"):
            if ctx.records.claim_waiting(sid, rid):
                ctx.records.transition("render", rid, "failed", only_from={"queued"}, error={
                    "code": "scene_failed", "message": f"its scene {sid} is {now['state'] if now else 'gone'}"})
        elif now["state"] == "ready" and ctx.records.claim_waiting(sid, rid):
            queue.enqueue_render(ctx.conn, ctx.settings.worker, rid)
    return ctx.records.get("render", rid), True


def get(ctx: Context, caller: Caller, rid: str) -> dict:
    return owned(ctx, caller, "render", rid)


def cancel(ctx: Context, caller: Caller, rid: str) -> dict:
    new = mark_canceled(ctx, caller, "render", rid)
    ctx.records.claim_waiting(new["scene_id"], rid)
    queue.stop(ctx.conn, "render", rid)
    return new


def remove(ctx: Context, rid: str) -> None:
    ctx.records.claim_waiting((ctx.records.get("render", rid) or {}).get("scene_id", ""), rid)
    ctx.records.transition("render", rid, "canceled", only_from=ACTIVE["render"])
    queue.stop(ctx.conn, "render", rid)
    queue.wait_stopped(ctx.conn, "render", rid)  # its horse may be writing frames for a moment
    queue.delete_job(ctx.conn, "render", rid)
    ctx.records.delete("render", rid)
    ctx.storage.delete_render(rid)


def delete(ctx: Context, caller: Caller, rid: str) -> None:
    get(ctx, caller, rid)
    remove(ctx, rid)


def page(ctx: Context, caller: Caller, sid: str, limit: int, cursor: str | None) -> tuple[list[dict], str | None]:
    owned(ctx, caller, "scene", sid)
    items, nxt = ctx.records.page("render", caller.tenant, limit, parse_cursor(cursor), scene_id=sid)
    return items, (str(nxt) if nxt is not None else None)


# -- results -------------------------------------------------------------------------------------------------

def result_file(ctx: Context, caller: Caller, rid: str, name: str) -> Stored:
    rec = get(ctx, caller, rid)
    if rec["state"] in ("failed", "canceled"):
        err = rec.get("error") or {}
        raise ApiError(409, "render_not_ready", f"render {rid} is {rec['state']} ({err.get('message')}); it has no "
                       "files: post a new render")
    if rec["state"] != "ready":
        raise ApiError(409, "render_not_ready", f"render {rid} is {rec['state']}; its files are there once it is "
                       "ready: poll the render and retry")
    return Stored(f"{render_key(rid)}/result/{name}",
                  lambda: ApiError(404, "not_found", f"render {rid} has no {name}"))


def frame_file(ctx: Context, caller: Caller, rid: str, index: int) -> Stored:
    rec = get(ctx, caller, rid)
    n = (rec.get("result") or {}).get("frames")
    if rec["state"] == "ready" and n is not None and not 0 <= index < n:
        raise ApiError(404, "not_found", f"render {rid} has frames 0..{n - 1}; there is no frame {index}")
    return result_file(ctx, caller, rid, f"frames/{index:05d}.png")


def view(rec: dict) -> dict:
    rid = rec["id"]
    links = {"self": f"/v1/renders/{rid}", "scene": f"/v1/scenes/{rec['scene_id']}"}
    if rec["state"] == "ready":
        links |= {"video": f"/v1/renders/{rid}/video.mp4", "frames_zip": f"/v1/renders/{rid}/frames.zip",
                  "frame": f"/v1/renders/{rid}/frames/{{index}}.png"}
    return public(rec) | {"links": links}
