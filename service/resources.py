"""What scenes and renders share: a tenant sees only its own, and canceling one is a guarded transition."""
from __future__ import annotations

from service.deps import Caller, Context
from service.errors import ApiError, not_found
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
