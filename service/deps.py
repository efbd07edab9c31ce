"""FastAPI dependencies: the shared context (settings, Redis, records, storage) and the caller's API key,
with its per-key request rate limit."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import redis
from fastapi import Depends, Header, Request

from service.errors import ApiError
from service.settings import ApiSettings
from worker.records import Records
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


async def get_caller(request: Request, ctx: Annotated[Context, Depends(get_context)],
               x_api_key: Annotated[str | None, Header(description="your API key (or `Authorization: Bearer`)")] = None,
               authorization: Annotated[str | None, Header(include_in_schema=False)] = None) -> Caller:
    secret = presented_key(x_api_key, authorization)
    session = request.cookies.get(SESSION_COOKIE) if not secret and request.method in ("GET", "HEAD") else None
    if not secret and not session:
        raise ApiError(401, "missing_api_key", "no API key: send your studio's key in the X-API-Key header; the "
                       "server's administrator creates keys (bullettime keys create NAME)",
                       headers={"WWW-Authenticate": "Bearer"})
    key, n, reset_s = ctx.records.authorize(secret, session=session)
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
