"""One error shape for every failure: {"error": {"code", "message", "field"?}} with a fitting status."""
from __future__ import annotations

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, *, field: str | None = None,
                 headers: dict[str, str] | None = None):
        self.status, self.code, self.message, self.field, self.headers = status, code, message, field, headers
        super().__init__(message)


def not_found(kind: str, rid: str) -> ApiError:
    return ApiError(404, "not_found", f"no {kind} {rid!r} for this API key; list yours with GET /v1/{kind}s")


def _body(code: str, message: str, field: str | None) -> dict:
    err = {"code": code, "message": message}
    if field:
        err["field"] = field
    return {"error": err}


async def api_error_handler(request: Request, exc: ApiError) -> JSONResponse:
    return JSONResponse(_body(exc.code, exc.message, exc.field), status_code=exc.status, headers=exc.headers)


async def validation_error_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    first = exc.errors()[0]
    if first.get("type") == "json_invalid":
        ctx = first.get("ctx") or {}
        return JSONResponse(_body("invalid_request", f"the request body is not valid JSON "
                                  f"({ctx.get('error', 'decode error')}); send a JSON object", None), status_code=422)
    loc = [str(x) for x in first.get("loc", ()) if x not in ("body", "query", "path", "header")]
    field = ".".join(loc).replace(".[", "[")
    msg = first.get("msg", "invalid value").removeprefix("Value error, ")
    return JSONResponse(_body("invalid_request", f"{field or 'request'}: {msg}", field or None), status_code=422)
