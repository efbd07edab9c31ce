"""A cap on every request body but the clip upload's, enforced before anything parses it: a render request
of a million cameras (116 MB) used to take 43 s and 1.6 GB of parsing before its 422, stalling the API."""
from __future__ import annotations

from typing import Callable

from fastapi.responses import JSONResponse

from service.errors import error_body


class BodyLimit:
    """ASGI middleware: a body over `limit` bytes is answered 413 at once (by its Content-Length, or as soon
    as the streamed bytes pass the limit); a smaller one is read whole and handed on. Requests for which
    `exempt(scope)` holds (the upload, which streams and checks its own limit) pass untouched."""

    def __init__(self, app, limit: int, exempt: Callable[[dict], bool]):
        self.app, self.limit, self.exempt = app, limit, exempt

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or self.exempt(scope):
            return await self.app(scope, receive, send)
        length = dict(scope.get("headers") or ()).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._refuse(scope, receive, send, f"is {int(length)} bytes")
        chunks, size, more = [], 0, True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            size += len(chunks[-1])
            if size > self.limit:
                return await self._refuse(scope, receive, send, "passed it while streaming in")
            more = msg.get("more_body", False)
        body, replayed = b"".join(chunks), False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        return await self.app(scope, replay, send)

    async def _refuse(self, scope, receive, send, what: str) -> None:
        response = JSONResponse(error_body(
            "body_too_large", f"the request body {what}, over this server's limit of {self.limit} bytes for a "
            "JSON request (a camera path of the most cameras a render may have fits well within it); send a "
            "shorter path", None), status_code=413, headers={"Connection": "close"})
        await response(scope, receive, send)
