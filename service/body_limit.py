"""Limits on every request body, enforced before anything parses it: a size cap on all but the clip upload's
(a render request of a million cameras, 116 MB, used to take 43 s and 1.6 GB of parsing before its 422,
stalling the API), and a stall timeout on all (a request announcing 5000 bytes that sent 100 held its
connection, and the server's shutdown, indefinitely)."""
from __future__ import annotations

import asyncio
from typing import Callable

from fastapi.responses import JSONResponse

from service.errors import error_body


class _BodyStalled(Exception):
    """No bytes of the body arrived within the stall timeout."""


class BodyLimit:
    """ASGI middleware: a body over `limit` bytes is answered 413 at once (by its Content-Length, or as soon
    as the streamed bytes pass the limit); a smaller one is read whole and handed on. Requests for which
    `exempt(scope)` holds (the upload, which streams and checks its own size limit) pass unbuffered. A body
    from which nothing arrives for `stall_s` seconds, exempt or not, is answered 408."""

    def __init__(self, app, limit: int, stall_s: float, exempt: Callable[[dict], bool]):
        self.app, self.limit, self.stall_s, self.exempt = app, limit, stall_s, exempt

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = body_done = False

        async def tracked_send(msg):
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        async def timed_receive():
            # only while the body is still arriving: afterwards a response may wait on receive() for the
            # client's disconnect as long as it streams
            nonlocal body_done
            if body_done:
                return await receive()
            try:
                msg = await asyncio.wait_for(receive(), self.stall_s)
            except TimeoutError:
                raise _BodyStalled from None
            body_done = msg["type"] != "http.request" or not msg.get("more_body", False)
            return msg

        try:
            if self.exempt(scope):
                return await self.app(scope, timed_receive, tracked_send)
            return await self._buffered(scope, timed_receive, tracked_send)
        except _BodyStalled:
            if not started:
                await self._refuse(scope, receive, send, 408, "body_stalled",
                                   f"no bytes of the request body arrived for {self.stall_s:g} s, before the "
                                   "length it announced; send the whole body at once, or check the connection")

    async def _buffered(self, scope, receive, send):
        length = dict(scope.get("headers") or ()).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._too_large(scope, receive, send, f"is {int(length)} bytes")
        chunks, size, more = [], 0, True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            size += len(chunks[-1])
            if size > self.limit:
                return await self._too_large(scope, receive, send, "passed it while streaming in")
            more = msg.get("more_body", False)
        body, replayed = b"".join(chunks), False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        return await self.app(scope, replay, send)

    async def _too_large(self, scope, receive, send, what: str) -> None:
        await self._refuse(scope, receive, send, 413, "body_too_large",
                           f"the request body {what}, over this server's limit of {self.limit} bytes for a JSON "
                           "request (a camera path of the most cameras a render may have fits well within it); "
                           "send a shorter path")

    @staticmethod
    async def _refuse(scope, receive, send, status: int, code: str, message: str) -> None:
        response = JSONResponse(error_body(code, message, None), status_code=status, headers={"Connection": "close"})
        await response(scope, receive, send)
