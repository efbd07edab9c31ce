"""What scenes and renders share: a tenant sees only its own, canceling one is a guarded transition,
creating one takes a capacity slot and honours an Idempotency-Key, listing them pages by cursor."""
from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Callable, Iterator

from service.deps import Caller, Context
from service.errors import ApiError, not_found
from worker import webhooks
from worker.records import ACTIVE


def public(rec: dict) -> dict:
    """A record as the API shows it: without the internal tenant, kind and listing sequence."""
    return {k: v for k, v in rec.items() if k not in ("tenant", "kind", "seq")}


def owned(ctx: Context, caller: Caller, kind: str, rid: str) -> dict:
    """The record, or 404: another tenant's resource does not exist for this key."""
    rec = ctx.records.get(kind, rid)
    if rec is None or rec["tenant"] != caller.tenant:
        raise not_found(kind, rid)
    return rec


def mark_canceled(ctx: Context, caller: Caller, kind: str, rid: str) -> dict:
    """Move an active resource to canceled; 409 when it is finished (or finished a moment ago)."""
    active = ACTIVE[kind]
    rec = owned(ctx, caller, kind, rid)
    if rec["state"] not in active:
        raise ApiError(409, "not_cancelable", f"{kind} {rid} is {rec['state']} already; only a "
                       f"{' or '.join(sorted(active))} {kind} can be canceled (DELETE removes it)")
    new = ctx.records.transition(kind, rid, "canceled", only_from=active,
                                 error={"code": "canceled", "message": f"canceled at your request; DELETE "
                                        f"removes the {kind} and its files"})
    if new is None:
        raise ApiError(409, "not_cancelable", f"{kind} {rid} became {owned(ctx, caller, kind, rid)['state']} "
                       "before the cancel arrived; DELETE removes it")
    return new


def fingerprint(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def check_webhook(ctx: Context, url) -> None:
    if url is not None and (problem := webhooks.url_problem(str(url), ctx.settings.allow_private_webhooks)):
        raise ApiError(422, "invalid_request", f"webhook_url: {problem}; give a URL this server may call",
                       field="webhook_url")


@contextlib.contextmanager
def capacity_slot(ctx: Context, caller: Caller, needed: bool = True) -> Iterator[str | None]:
    """A slot of the tenant's limit of queued or running scenes and renders, taken atomically before the body
    is read (429 when none is free) and given back on the way out unless `create` made it the new job's.
    `needed=False` (an Idempotency-Key replay, which creates nothing) takes none."""
    if not needed:
        yield None
        return
    limit = ctx.settings.max_active_jobs
    slot, active = ctx.records.reserve_slot(caller.tenant, limit)
    if slot is None:
        raise ApiError(429, "too_many_active_jobs", f"this key's tenant has {active} scenes or renders queued, "
                       f"running or being uploaded, and this server's limit is {limit}; wait for one to finish "
                       "(or cancel one) and retry", headers={"Retry-After": "30"})
    try:
        yield slot
    finally:
        ctx.records.release_slot(caller.tenant, slot)


def is_replay(ctx: Context, caller: Caller, key: str | None) -> bool:
    """Whether an Idempotency-Key already names a created resource (a replay skips the capacity check)."""
    return bool(key) and (ctx.records.idempotency_peek(caller.tenant, key) or {}).get("id") is not None


def idempotent(ctx: Context, caller: Caller, key: str | None, fp: str, kind: str) -> dict | None:
    """With an Idempotency-Key: the record an earlier identical request created (None: go on and create)."""
    if not key:
        return None
    if len(key) > 255:
        raise ApiError(400, "invalid_idempotency_key", "the Idempotency-Key header is over 255 characters")
    seen = ctx.records.idempotency_claim(caller.tenant, key, fp)
    if seen is None:
        return None
    if seen["fingerprint"] != fp:
        raise ApiError(422, "idempotency_key_reused", "this Idempotency-Key was used for a different request; "
                       "use a new key for a new request")
    if seen["id"] is None:
        raise ApiError(409, "idempotency_in_progress", "a request with this Idempotency-Key is still being "
                       "processed; retry in a moment", headers={"Retry-After": "2"})
    rec = ctx.records.get(kind, seen["id"])
    if rec is None:
        raise ApiError(410, "idempotent_resource_deleted", f"the {kind} this Idempotency-Key created "
                       f"({seen['id']}) was deleted since; use a new key to create another")
    return rec


@contextlib.contextmanager
def creating(ctx: Context, caller: Caller, key: str | None, fp: str, rid: str,
             undo: Callable[[], None]) -> Iterator[None]:
    """The creation of resource `rid` under an Idempotency-Key `key` (or none): a failure (the client then gets
    a 5xx or 4xx) runs `undo`, which removes whatever was half-made, and frees the key for a retry; success
    stores key -> rid, so a replay finds the resource."""
    try:
        yield
    except BaseException:
        undo()
        if key:
            ctx.records.idempotency_release(caller.tenant, key)
        raise
    if key:
        ctx.records.idempotency_store(caller.tenant, key, fp, rid)


def usage(ctx: Context, caller: Caller) -> dict:
    s = ctx.settings
    active, under_way = ctx.records.active_jobs(caller.tenant)
    return {"stored_bytes": ctx.records.stored_bytes(caller.tenant), "quota_bytes": s.storage_quota_bytes or None,
            "active_jobs": active, "requests_under_way": under_way, "max_active_jobs": s.max_active_jobs}


def parse_cursor(cursor: str | None) -> int | None:
    if cursor is None:
        return None
    try:
        return int(cursor)
    except ValueError:
        raise ApiError(422, "invalid_request", f"cursor: {cursor!r} is not a cursor from a previous page",
                       field="cursor") from None
