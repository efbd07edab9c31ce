"""/v1/session: check an API key and give the browser a read-only session cookie for media and downloads."""
from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.deps import SESSION_COOKIE, SESSION_TTL_S, CallerDep, CtxDep
from service.openapi import errors
from service.schemas import SessionView

router = APIRouter(prefix="/v1/session", tags=["session"])


@router.post("", response_model=SessionView, summary="check the key (header) and set the read-only session cookie")
def open_session(request: Request, response: Response, ctx: CtxDep, caller: CallerDep):
    token = ctx.records.open_session(caller.key_hash, SESSION_TTL_S)
    response.set_cookie(SESSION_COOKIE, token, max_age=SESSION_TTL_S, path="/v1", httponly=True,
                        samesite="strict", secure=request.url.scheme == "https")
    return {"tenant": caller.tenant, "key_name": caller.key_name}


@router.delete("", status_code=204, summary="sign out: end the session and drop its cookie", responses=errors(503))
def close_session(request: Request, ctx: CtxDep) -> Response:
    if token := request.cookies.get(SESSION_COOKIE):
        ctx.records.close_session(token)
    response = Response(status_code=204)
    response.delete_cookie(SESSION_COOKIE, path="/v1", httponly=True, samesite="strict",
                           secure=request.url.scheme == "https")
    return response
