"""One error shape for every failure: {"error": {"code", "message", "field"?}} with a fitting status."""
from __future__ import annotations

import logging

import redis
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException
from starlette.routing import Match

from worker.storage import store_failure

log = logging.getLogger("bullettime.api")


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, *, field: str | None = None,
                 headers: dict[str, str] | None = None):
        self.status, self.code, self.message, self.field, self.headers = status, code, message, field, headers
        super().__init__(message)


# what a message quotes of a client's own string (an id, a path): enough to recognise, never its whole 100 KB
ECHO_CHARS = 80


def echo(text: str) -> str:
    """A client's string as a message quotes it: repr, cut to ECHO_CHARS with the length said."""
    return repr(text) if len(text) <= ECHO_CHARS else f"{text[:ECHO_CHARS]!r}... ({len(text)} characters)"


def not_found(kind: str, rid: str) -> ApiError:
    where = "GET /v1/scenes" if kind == "scene" else "GET /v1/scenes/{scene_id}/renders"
    return ApiError(404, "not_found", f"no {kind} {echo(rid)} for this API key; list yours with {where}")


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


# what FastAPI raises when a body is not JSON it can decode (e.g. nested past the parser's recursion limit)
BODY_PARSE_DETAIL = "There was an error parsing the body"


def allowed_methods(request: Request) -> str:
    """Every method some route takes on this path (a path's GET and HEAD are separate routes: Starlette's own
    Allow names the first one's only). `app.state.routes`: every route of the app's routers (create_app)."""
    methods: set[str] = set()
    for route in request.app.state.routes:
        match, _ = route.matches({**request.scope, "method": ""})
        if match != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return ", ".join(sorted(methods))


async def http_error_handler(request: Request, exc: HTTPException) -> JSONResponse:
    path, headers = echo(request.url.path), dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 400 and exc.detail == BODY_PARSE_DETAIL:
        return JSONResponse(error_body("invalid_request", "the request body could not be parsed as JSON (nested "
                                       "too deep, or not UTF-8); send a JSON object", None), status_code=422)
    if exc.status_code == 404:
        msg = (f"there is no {path}; drop the trailing slash" if request.url.path.endswith("/") and
               request.url.path != "/" else f"there is no {path}; the API is under /v1 (see /docs)")
    elif exc.status_code == 405:
        headers["Allow"] = allowed_methods(request)
        msg = f"{request.method} is not allowed on {path}; it takes {headers['Allow']} (see /docs)"
    else:
        msg = str(exc.detail)
    code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
    return JSONResponse(error_body(code, msg, None), status_code=exc.status_code, headers=headers or None)


async def unexpected_error_handler(request: Request, exc: Exception) -> JSONResponse:
    if isinstance(exc, redis.RedisError):
        return JSONResponse(error_body("unavailable", "the queue's database cannot be reached right now; retry in a "
                                  "few seconds", None), status_code=503, headers={"Retry-After": "5"})
    if failure := store_failure(exc):
        log.warning("object store failed on %s %s: %s", request.method, request.url.path, failure)
        return JSONResponse(error_body("storage_unavailable", f"the server's file store failed ({failure}) after "
                                       "retries; retry in a minute", None), status_code=503,
                            headers={"Retry-After": "30"})
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return JSONResponse(error_body("internal_error", "the server failed on this request; it is logged. Retry, and "
                              "if it happens again report the time and request", None), status_code=500)
