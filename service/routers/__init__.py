"""The /v1 routers (scenes, renders, session), the unauthenticated health checks and the web page."""
from __future__ import annotations

from fastapi import APIRouter


class ReadRouter(APIRouter):
    """An APIRouter whose GET routes answer HEAD too (headers only), as `curl -I` and a browser's checks of a
    media link expect; the HEAD twin stays out of the OpenAPI spec, which lists the GET."""

    def get(self, path: str, **kwargs):
        as_get = super().get(path, **kwargs)
        as_head = super().head(path, **(kwargs | {"include_in_schema": False}))

        def register(fn):
            as_head(fn)
            return as_get(fn)
        return register
