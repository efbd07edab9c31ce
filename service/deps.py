"""FastAPI dependencies: the shared context (settings, Redis, records, storage) and the caller's API key,
with its per-key request rate limit."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import redis
from fastapi import Depends, Header, Request

from service.errors import ApiError
from service.settings import ApiSettings
from worker.records import AuthThrottled, Records
from worker.storage import Storage


@dataclass
class Context:
    settings: ApiSettings
    conn: redis.Redis
    records: Records
    storage: Storage


@dataclass(frozen=True)
class Caller:
    tenant: str
    key_name: str
    key_hash: str


async def get_context(request: Request) -> Context:
    return request.app.state.ctx


# The web page's <video>, <img> and download links cannot send a header: POST /v1/session puts a session token
# (random, stored hashed in Redis, expiring, ended on sign-out and with its key; never the key itself) in an
# HttpOnly, SameSite=Strict cookie, honoured for reads only (GET/HEAD), so it cannot be used for cross-site writes.
SESSION_COOKIE = "bt_session"
SESSION_TTL_S = 7 * 24 * 3600


def presented_key(x_api_key: str | None, authorization: str | None) -> str | None:
    """The key a request sends: X-API-Key, else `Authorization: Bearer <key>`."""
    if x_api_key is None and authorization and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    return x_api_key


# where a caller authenticated before its request's body was read (`authenticate_first`) is kept in the scope
CALLER_STATE = "caller"


async def get_caller(request: Request, ctx: Annotated[Context, Depends(get_context)],
               x_api_key: Annotated[str | None, Header(description="your API key (or `Authorization: Bearer`)")] = None,
               authorization: Annotated[str | None, Header(include_in_schema=False)] = None) -> Caller:
    known = request.scope.get("state", {}).get(CALLER_STATE)
    return known if known is not None else authenticate(ctx, request, presented_key(x_api_key, authorization))


async def authenticate_first(scope) -> Caller:
    """The caller of a request whose body is still to come (service/body_limit.py): raises ApiError as the
    dependency does; the caller is kept in the scope, so the request is counted against its rate once."""
    request = Request(scope)
    ctx = request.app.state.ctx
    caller = authenticate(ctx, request, presented_key(request.headers.get("x-api-key"),
                                                      request.headers.get("authorization")))
    scope.setdefault("state", {})[CALLER_STATE] = caller
    return caller


def authenticate(ctx: Context, request: Request, secret: str | None) -> Caller:
    """The caller a request's key (or, for reads, its session cookie) names, counted against the key's rate."""
    session = request.cookies.get(SESSION_COOKIE) if not secret and request.method in ("GET", "HEAD") else None
    if not secret and not session:
        raise ApiError(401, "missing_api_key", "no API key: send your studio's key in the X-API-Key header; the "
                       "server's administrator creates keys (bullettime keys create NAME)",
                       headers={"WWW-Authenticate": "Bearer"})
    try:
        key, n, reset_s = ctx.records.authorize(secret, session=session, client=request.client.host if
                                                request.client else "", max_failures=ctx.settings.auth_failures_per_minute)
    except AuthThrottled as e:
        raise ApiError(429, "too_many_failed_attempts", f"more than {ctx.settings.auth_failures_per_minute} "
                       f"requests with an unknown key or an ended session from your address in a minute; retry in "
                       f"{e.reset_s} s with a valid key", headers={"Retry-After": str(e.reset_s)}) from None
    if key is None and session:
        raise ApiError(401, "session_expired", "this page's session has ended (signed out, expired after "
                       f"{SESSION_TTL_S // 86400} days, or its key was revoked): sign in again with your API key",
                       headers={"WWW-Authenticate": "Bearer"})
    if key is None:
        raise ApiError(401, "invalid_api_key", "this API key is not known (or was revoked): check it for a typo, "
                       "or ask the server's administrator for a new one", headers={"WWW-Authenticate": "Bearer"})
    limit = ctx.settings.rate_limit_per_minute
    if n > limit:
        raise ApiError(429, "rate_limited", f"more than {limit} requests a minute with this key; retry in "
                       f"{reset_s} s", headers={"Retry-After": str(reset_s)})
    return Caller(tenant=key["tenant"], key_name=key["name"], key_hash=key["hash"])


CtxDep = Annotated[Context, Depends(get_context)]
CallerDep = Annotated[Caller, Depends(get_caller)]
