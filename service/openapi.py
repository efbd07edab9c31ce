"""The error statuses in the OpenAPI spec: every route lists each status it can answer with the one error
shape, so a generated client knows them. What every route of a kind shares (a key, a path id, a body, an
Idempotency-Key) is derived here from the route itself; a route adds its own with `errors(...)`."""
from __future__ import annotations

from fastapi.dependencies.utils import get_flat_params
from fastapi.routing import APIRoute

from service.deps import get_caller
from service.schemas import ErrorResponse

MEANING = {
    400: "the request is malformed, or the upload is not what it claims (error.code says which)",
    401: "no API key, an unknown or revoked one, or an ended page session",
    404: "no such resource for this key",
    408: "the request body stopped arriving",
    409: "the resource's state does not allow this yet (or any more)",
    410: "the resource this Idempotency-Key created was deleted",
    413: "the body is over this server's limit",
    415: "the body is not of a type this route takes",
    422: "a field is invalid; error.field names it",
    429: "over the key's request rate, or the tenant's limit of active jobs (Retry-After says when to retry)",
    503: "the queue's database cannot be reached right now (Retry-After)",
    507: "the server's disk has no room for the upload",
}


def errors(*statuses: int) -> dict[int, dict]:
    """`responses=` for a route's own error statuses."""
    return {s: {"model": ErrorResponse, "description": MEANING[s]} for s in statuses}


def _shared(route: APIRoute) -> set[int]:
    statuses = set()
    if any(d.call is get_caller for d in route.dependant.dependencies):
        statuses |= {401, 429, 503}
    if get_flat_params(route.dependant):
        statuses.add(422)  # where FastAPI would list its own validation error instead
    if route.dependant.path_params:
        statuses.add(404)
    if route.body_field is not None or "requestBody" in (route.openapi_extra or {}):
        statuses |= {408, 413, 415, 422}
    if any(p.alias == "Idempotency-Key" for p in route.dependant.header_params):
        statuses |= {400, 409, 410}
    return statuses


def document_errors(routes) -> None:
    """Add the statuses each API route shares with its kind to its documented responses."""
    for route in routes:
        if isinstance(route, APIRoute) and route.include_in_schema:
            route.responses = errors(*sorted(_shared(route) - set(route.responses))) | route.responses
