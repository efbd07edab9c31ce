"""One error shape for every failure: {"error": {"code", "message", "field"?}} with a fitting status."""
from __future__ import annotations

import logging

import redis
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

log = logging.getLogger("bullettime.api")


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, *, field: str | None = None,
                 headers: dict[str, str] | None = None):
        self.status, self.code, self.message, self.field, self.headers = status, code, message, field, headers
        super().__init__(message)


def not_found(kind: str, rid: str) -> ApiError:
    where = "GET /v1/scenes" if kind == "scene" else "GET /v1/scenes/{scene_id}/renders"
    return ApiError(404, "not_found", f"no {kind} {rid!r} for this API key; list yours with {where}")


def error_body(code: str, message: str, field: str | None) -> dict:
    err = {"code": code, "message": message}
    if field:
        err["field"] = field
    return {"error": err}


async def api_error_handler(request: Request, exc: ApiError) -> JSONResponse:
    return JSONResponse(error_body(exc.code, exc.message, exc.field), status_code=exc.status, headers=exc.headers)


async def validation_error_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    first = exc.errors()[0]
    if first.get("type") == "json_invalid":
        ctx = first.get("ctx") or {}
        return JSONResponse(error_body("invalid_request", f"the request body is not valid JSON "
                                  f"({ctx.get('error', 'decode error')}); send a JSON object", None), status_code=422)
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if tuple(first.get("loc", ())) == ("body",) and not (ctype == "application/json" or ctype.endswith("+json")):
        return JSONResponse(error_body("unsupported_media_type", f"the body must be a JSON object sent with "
                                       f"Content-Type: application/json, not {ctype or 'no Content-Type'}", None),
                            status_code=415)
    loc = [str(x) for x in first.get("loc", ()) if x not in ("body", "query", "path", "header")]
    field = ".".join(loc).replace(".[", "[")
    msg = first.get("msg", "invalid value").removeprefix("Value error, ")
    return JSONResponse(error_body("invalid_request", f"{field or 'request'}: {msg}", field or None), status_code=422)


async def http_error_handler(request: Request, exc: HTTPException) -> JSONResponse:
    code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
    msg = {404: f"there is no {request.url.path}; the API is under /v1 (see /docs)",
           405: f"{request.method} is not allowed on {request.url.path} (see /docs)"}.get(exc.status_code,
                                                                                        str(exc.detail))
    return JSONResponse(error_body(code, msg, None), status_code=exc.status_code, headers=getattr(exc, "headers", None))


async def unexpected_error_handler(request: Request, exc: Exception) -> JSONResponse:
    if isinstance(exc, redis.RedisError):
        return JSONResponse(error_body("unavailable", "the queue's database cannot be reached right now; retry in a "
                                  "few seconds", None), status_code=503, headers={"Retry-After": "5"})
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return JSONResponse(error_body("internal_error", "the server failed on this request; it is logged. Retry, and "
                              "if it happens again report the time and request", None), status_code=500)
