"""What the scene endpoints do: create (upload -> records -> prepare queued), read, cancel, delete, and the
scene's cameras and preset paths. Route functions only call these."""
from __future__ import annotations

import json
from typing import NamedTuple

from service import renders
from service.deps import Caller, Context
from service.downloads import Stored
from service.errors import ApiError
from service.resources import check_webhook, creating, fingerprint, idempotent, mark_canceled, owned
from service.resources import parse_cursor, public
from service.schemas import SceneOptions
from service.uploads import Upload
from worker import queue
from worker.records import ACTIVE, new_id
from nsff_core.prepare.options import SUBJECT_SHEET, SUBJECT_STAGE
from worker.specs import PresetSpec
from worker.storage import live_key, moment_key, prepared_key, upload_key


def check_options(ctx: Context, opts: SceneOptions) -> dict:
    """The scene's resolved training config (JSON), or a 422 now, not a failed training later: config overrides
    the training preset does not take, or a webhook URL that will not be called. (May resolve DNS: call it off
    the event loop.)"""
    try:
        train_config = ctx.settings.worker.training(opts.preset, opts.config).to_json()
    except ValueError as e:
        raise ApiError(422, "invalid_request", f"config: {e}", field="config") from None
    check_webhook(ctx, opts.webhook_url)
    return train_config


def check_range(opts: SceneOptions, upload: Upload) -> None:
    """`start` inside the clip, as its container gives its length: past it, prepare would fail minutes later
    with no frame read (an `end` past the clip just reads to its end)."""
    length = upload.duration_s
    if length is None:
        return
    if opts.start is not None and opts.start >= length:
        raise ApiError(422, "invalid_request", f"start: {opts.start:g} s is past the end of the clip, which is "
                       f"{length:.2f} s long; give a start before it", field="start")


def _over_quota(ctx: Context, used: int, size: int | None) -> ApiError:
    more = f"this upload of {size} bytes would take that" if size is not None else "a new upload would take that"
    return ApiError(413, "storage_quota_exceeded", f"your scenes and renders keep {used} bytes in storage; {more} "
                    f"past your quota of {ctx.settings.storage_quota_bytes} bytes. Delete scenes you no longer need "
                    "(DELETE /v1/scenes/{id}: canceled and failed scenes keep their upload and files until then) and "
                    "upload again")


def check_room(ctx: Context, caller: Caller, size: int | None) -> None:
    """Before the body: a 413 when the tenant's quota is used up, or the `size` the request announces passes it."""
    quota = ctx.settings.storage_quota_bytes
    if not quota:
        return
    used = ctx.records.stored_bytes(caller.tenant)
    if used >= quota or (size is not None and used + size > quota):
        raise _over_quota(ctx, used, size)


def create(ctx: Context, caller: Caller, opts: SceneOptions, train_config: dict, upload: Upload,
           idem_key: str | None, slot: str | None) -> tuple[dict, bool]:
    """(record, created): a new scene with the upload kept as sent and its prepare stage queued, in the
    capacity slot `slot` (`resources.capacity_slot`); `train_config` is `check_options`'s."""
    try:
        check_range(opts, upload)
    except ApiError:
        upload.path.unlink(missing_ok=True)
        raise
    options = opts.spec().model_dump(mode="json")
    fp = fingerprint("scene", options, opts.name, str(opts.webhook_url or ""), upload.sha256)
    try:
        earlier = idempotent(ctx, caller, idem_key, fp, "scene")
    except ApiError:
        upload.path.unlink(missing_ok=True)
        raise
    if earlier is not None:
        upload.path.unlink(missing_ok=True)
        return earlier, False
    sid = new_id("scene")

    def undo():
        upload.path.unlink(missing_ok=True)
        ctx.records.delete("scene", sid)
        ctx.records.release_storage(caller.tenant, sid)
        ctx.storage.delete_scene(sid)

    with creating(ctx, caller, idem_key, fp, sid, undo):
        # counted at once, atomically beside parallel uploads (what the workers store is added as they store it)
        fits, used = ctx.records.claim_storage(caller.tenant, sid, upload.size, ctx.settings.storage_quota_bytes)
        if not fits:
            raise _over_quota(ctx, used, upload.size)
        name = "clip" + upload.ext if upload.kind == "video" else "capture.zip"
        ctx.storage.put_file(f"{upload_key(sid)}/{name}", upload.path, move=True)
        rec = ctx.records.create("scene", {
            "id": sid, "tenant": caller.tenant, "name": opts.name, "state": "queued", "stage": "prepare",
            "options": options, "train_config": train_config,
            "webhook_url": str(opts.webhook_url) if opts.webhook_url else None,
            "input": {"kind": upload.kind, "file": name, "bytes": upload.size, "sha256": upload.sha256,
                      "content_type": upload.content_type},
            "progress": {"fraction": 0.0, "message": "queued: waiting for a free worker to prepare the clip",
                         "eta_s": None}}, slot=slot)
        queue.enqueue_prepare(ctx.conn, ctx.settings.worker, sid)
    return rec, True


def get(ctx: Context, caller: Caller, sid: str) -> dict:
    return owned(ctx, caller, "scene", sid)


def cancel(ctx: Context, caller: Caller, sid: str) -> dict:
    new = mark_canceled(ctx, caller, "scene", sid)
    for stage in ("prepare", "train"):
        queue.stop(ctx.conn, stage, sid)
    for rid in ctx.records.waiting(sid):
        if ctx.records.claim_waiting(sid, rid):
            ctx.records.transition("render", rid, "canceled", only_from={"queued"}, error={
                "code": "scene_canceled", "message": f"its scene {sid} was canceled"})
    return new


def delete(ctx: Context, caller: Caller, sid: str) -> None:
    """Stop whatever runs for the scene and its renders, then remove their records and files."""
    get(ctx, caller, sid)
    for rid in ctx.records.render_ids(sid):
        renders.remove(ctx, rid)
    ctx.records.transition("scene", sid, "canceled", only_from=ACTIVE["scene"])  # a running job stops writing
    for stage in ("prepare", "train"):
        queue.stop(ctx.conn, stage, sid)
    for stage in ("prepare", "train"):  # its horse may still be writing a checkpoint for a moment
        queue.wait_stopped(ctx.conn, stage, sid)
        queue.delete_job(ctx.conn, stage, sid)
    ctx.records.delete("scene", sid)
    ctx.storage.delete_scene(sid)


def page(ctx: Context, caller: Caller, limit: int, cursor: str | None) -> tuple[list[dict], str | None]:
    items, nxt = ctx.records.page("scene", caller.tenant, limit, parse_cursor(cursor))
    return items, (str(nxt) if nxt is not None else None)


# -- files ---------------------------------------------------------------------------------------------------

def _not_prepared(rec: dict) -> ApiError:
    hint = "create a new scene" if rec["state"] in ("failed", "canceled") else "poll the scene and retry"
    return ApiError(409, "scene_not_prepared", f"scene {rec['id']} is {rec['state']}: its cameras are known once "
                    f"prepare has finished; {hint}")


def transforms_file(ctx: Context, caller: Caller, sid: str) -> Stored:
    rec = get(ctx, caller, sid)
    if rec["state"] in ("queued", "preparing"):
        raise _not_prepared(rec)
    return Stored(f"{prepared_key(sid)}/transforms.json", lambda: _not_prepared(rec))


def preset_path(ctx: Context, caller: Caller, sid: str, spec: PresetSpec) -> dict:
    """A preset camera path (nerfstudio JSON) from the scene's cameras, to edit and post back as a render."""
    from nsff_core.camera_paths import cameras_of
    from nsff_core.shots import shot_path

    transforms = transforms_file(ctx, caller, sid)
    try:
        data = ctx.storage.read_bytes(transforms.key)
    except FileNotFoundError:
        raise transforms.missing() from None
    c2w, times, intr = cameras_of(data)
    return shot_path(spec.shot(), c2w, times, intr).to_json()


def points_file(ctx: Context, caller: Caller, sid: str) -> Stored:
    """The static 3D points (binary PLY) in the cameras' world frame, to draw the scene in a shot designer."""
    transforms = transforms_file(ctx, caller, sid)

    def missing() -> ApiError:  # no prepared scene at all is the cameras' 409, as for the cameras themselves
        if ctx.storage.size(transforms.key) is None:
            return transforms.missing()
        return ApiError(404, "no_points", f"scene {sid} has no point cloud")

    return Stored(f"{prepared_key(sid)}/sparse/points3D.ply", missing)


def _baked_index(ctx: Context, caller: Caller, sid: str, key: str, code: str, what: str, made: str, to: str
                 ) -> tuple[dict, ApiError]:
    """The index (the stored JSON at `key`) of what training bakes for a ready scene, with the 404 `code` to raise
    should a file it lists be gone; a 404 `code` if the scene is not ready or was trained before it was baked.
    `what`, `made`, `to`: how the messages name it and what uploading again gives ("its frozen moment";
    "frozen moments were" made; "see it in 3D")."""
    rec = get(ctx, caller, sid)

    def missing(why: str) -> ApiError:
        return ApiError(404, code, f"scene {sid} {why}")

    if rec["state"] != "ready":
        raise missing(f"is {rec['state']}: {what} is made when training ends; poll the scene")
    try:
        index = json.loads(ctx.storage.read_bytes(key))
    except FileNotFoundError:
        raise missing(f"was trained before {made} made: upload it again to {to}") from None
    return index, missing(f"has lost part of {what}: upload it again to {to}")


class Moment(NamedTuple):
    """A frozen moment to send: its stored blocks in order (static, then the dynamic layer at `time`)."""

    keys: list[str]
    sizes: list[int]
    time: float
    points: int


def moment(ctx: Context, caller: Caller, sid: str, time: float) -> Moment:
    """The frozen moment nearest `time` (baked when training ends at the frames' times and between them): the
    static points and that moment's moving ones, as nsff_core.moment writes them."""
    folder = moment_key(sid)
    index, lost = _baked_index(ctx, caller, sid, f"{folder}/moment.json", "no_moment", "its frozen moment",
                               "frozen moments were", "see it in 3D")
    frame = min(index["frames"], key=lambda f: abs(f["time"] - time))
    keys = [f"{folder}/{index['static']['file']}", f"{folder}/{frame['file']}"]
    sizes = [ctx.storage.size(k) for k in keys]
    if None in sizes:
        raise lost
    return Moment(keys, sizes, frame["time"], index["static"]["points"] + frame["points"])


class Live(NamedTuple):
    """The live player's data to send: its index (nsff_core.live_scene's live.json) and its frames' stored blocks."""

    index: dict
    keys: list[str]
    sizes: list[int]


def live(ctx: Context, caller: Caller, sid: str) -> Live:
    """What the page's live player draws: the run's baked geometry, every source frame's block in the index's
    order, each checked against the size the index states."""
    folder = live_key(sid)
    index, lost = _baked_index(ctx, caller, sid, f"{folder}/live.json", "no_live", "its live view",
                               "the live view was", "play it live")
    keys = [f"{folder}/{f['file']}" for f in index["frames"]]
    sizes = [ctx.storage.size(k) for k in keys]
    if sizes != [f["bytes"] for f in index["frames"]]:
        raise lost
    return Live(index, keys, sizes)


def subject_sheet(ctx: Context, caller: Caller, sid: str) -> Stored:
    """What prepare took as the subject: six frames with its silhouette tinted."""
    rec = get(ctx, caller, sid)
    if rec["state"] in ("queued", "preparing"):
        raise _not_prepared(rec)

    def missing() -> ApiError:
        why = (rec.get("prepare") or {}).get("subject", {}).get("why_none", "it was prepared before subjects were")
        return ApiError(404, "no_subject", f"scene {sid} has no subject of its own ({why}): its moving pixels stand "
                        "for it; to mark it, upload the clip again with subject_box=TIME,X0,Y0,X1,Y1")

    if not _has_subject(rec):
        raise missing()
    return Stored(f"{prepared_key(sid)}/{SUBJECT_STAGE}/{SUBJECT_SHEET}", missing)


def _has_subject(rec: dict) -> bool:
    return (rec.get("prepare") or {}).get("subject", {}).get("seed", "none") != "none"


def preview_file(ctx: Context, caller: Caller, sid: str) -> Stored:
    """The training preview, whose key the train stage records once the preview is stored."""
    key = get(ctx, caller, sid).get("preview")

    def missing() -> ApiError:
        return ApiError(404, "no_preview", f"scene {sid} has no preview yet; one appears during training")

    if key is None:
        raise missing()
    return Stored(key, missing)


def view(rec: dict) -> dict:
    """The scene as the API shows it, its links from the record alone (no storage request: a page polls it)."""
    sid = rec["id"]
    links = {"self": f"/v1/scenes/{sid}", "renders": f"/v1/scenes/{sid}/renders"}
    if rec.get("prepare"):  # recorded when the prepared scene was stored
        links["cameras"] = f"/v1/scenes/{sid}/cameras"
        links["points"] = f"/v1/scenes/{sid}/points.ply"
        if _has_subject(rec):
            links["subject"] = f"/v1/scenes/{sid}/subject.jpg"
    if rec["state"] == "ready":
        links["moment"] = f"/v1/scenes/{sid}/moment"
        links["live"] = f"/v1/scenes/{sid}/live.json"
    if rec.get("preview"):
        links["preview"] = f"/v1/scenes/{sid}/preview.png"
    return public(rec) | {"links": links}
