"""/v1/session: check an API key and give the browser a read-only cookie for media and downloads."""
from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.deps import SESSION_COOKIE, CallerDep, presented_key
from service.schemas import SessionView

router = APIRouter(prefix="/v1/session", tags=["session"])


@router.post("", response_model=SessionView, summary="check the key (header) and set the read-only media cookie")
def open_session(request: Request, response: Response, caller: CallerDep):
    key = presented_key(request.headers.get("x-api-key"), request.headers.get("authorization"))
    response.set_cookie(SESSION_COOKIE, key, max_age=7 * 24 * 3600, path="/v1", httponly=True, samesite="strict",
                        secure=request.url.scheme == "https")
    return {"tenant": caller.tenant, "key_name": caller.key_name}


@router.delete("", status_code=204, summary="sign out: drop the media cookie")
def close_session() -> Response:
    response = Response(status_code=204)
    response.delete_cookie(SESSION_COOKIE, path="/v1")
    return response
