"""Limits on every request body, enforced before anything parses it:
- the caller authenticated before a byte of a body is read (a 4 MB body cost 18 s of parsing without a key);
- a size cap on all but the clip upload's (a render request of a million cameras, 116 MB, used to take 43 s and
  1.6 GB of parsing before its 422, stalling the API);
- caps on a JSON body's keys and nesting, counted on the bytes before it is parsed (355k unknown keys in 4 MB
  took 2.2 s of validation on the event loop);
- a stall timeout (a request announcing 5000 bytes that sent 100 held its connection indefinitely), a total
  deadline on a JSON body, and a minimum average rate for an upload (a body dripped a byte every 10 s was never
  cut, and an upload kept its job slot).
"""
from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Awaitable, Callable

import numpy as np
from fastapi.responses import JSONResponse

from service.errors import ApiError, error_body

# a render's camera path of the most cameras it may have (2000) holds ~8000 keys and nests 4 deep
MAX_JSON_KEYS = 50_000
MAX_JSON_DEPTH = 32


_NOT_BRACKETS = bytes(c for c in range(256) if c not in b"[]{}")


class JsonShape:
    """(keys, nesting depth) of a JSON document counted on its bytes as they arrive, without parsing: `":` pairs
    and the running balance of brackets, a chunk at a time (so no one step of the event loop counts 4 MB).
    Upper bounds: a string holding `":` or brackets counts too."""

    def __init__(self):
        self.keys = self.depth = self._level = 0
        self._last = b""

    def feed(self, chunk: bytes) -> None:
        self.keys += (self._last + chunk[:1]).count(b'":') + chunk.count(b'":')  # a pair split between chunks
        self._last = chunk[-1:]
        brackets = np.frombuffer(chunk.translate(None, _NOT_BRACKETS), np.uint8)
        if len(brackets):
            level = self._level + np.cumsum(np.where((brackets == ord("{")) | (brackets == ord("[")), 1, -1))
            self.depth, self._level = max(self.depth, int(level.max())), int(level[-1])


@dataclass(frozen=True)
class Pace:
    """How a body must arrive: no gap over `stall_s`; a JSON body whole within `deadline_s`; an upload, once
    past `grace_s`, averaging at least `min_bytes_per_s`."""

    stall_s: float
    deadline_s: float
    min_bytes_per_s: int
    grace_s: float


class _BodyStalled(Exception):
    """The body did not arrive as `Pace` asks; the message says how."""


def declared_length(scope) -> int | None:
    """The request's Content-Length, None without a readable one."""
    length = dict(scope.get("headers") or ()).get(b"content-length")
    return int(length) if length is not None and length.isdigit() else None


def _has_body(scope) -> bool:
    return bool(declared_length(scope)) or b"transfer-encoding" in dict(scope.get("headers") or ())


class BodyLimit:
    """ASGI middleware: a request to the API with a body has its caller authenticated first (`authenticate`,
    raising ApiError). A body over `limit` bytes is answered 413 at once (by its Content-Length, or as soon as
    the streamed bytes pass the limit); a smaller one is read whole, its keys and nesting checked, and handed
    on. Requests for which `exempt(scope)` holds (the upload, which streams and checks its own size limit)
    pass unbuffered. A body that does not arrive at `pace`, exempt or not, is answered 408."""

    def __init__(self, app, limit: int, pace: Pace, exempt: Callable[[dict], bool],
                 authenticate: Callable[[dict], Awaitable[object]]):
        self.app, self.limit, self.pace, self.exempt, self.authenticate = app, limit, pace, exempt, authenticate

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        exempt = self.exempt(scope)
        started = body_done = False
        t0, received = time.monotonic(), 0

        async def tracked_send(msg):
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        async def timed_receive():
            # only while the body is still arriving: afterwards a response may wait on receive() for the
            # client's disconnect as long as it streams
            nonlocal body_done, received
            if body_done:
                return await receive()
            wait = self.pace.stall_s if exempt else min(self.pace.stall_s, t0 + self.pace.deadline_s - time.monotonic())
            try:
                msg = await asyncio.wait_for(receive(), max(wait, 0.0))
            except TimeoutError:
                if wait < self.pace.stall_s:
                    raise _BodyStalled(f"the request body was not whole {self.pace.deadline_s:g} s after its "
                                       "request began; send it at once, or check the connection") from None
                raise _BodyStalled(f"no bytes of the request body arrived for {self.pace.stall_s:g} s, before "
                                   "the length it announced; send the whole body at once, or check the "
                                   "connection") from None
            received += len(msg.get("body", b""))
            elapsed = time.monotonic() - t0
            if exempt and elapsed > self.pace.grace_s and received < self.pace.min_bytes_per_s * elapsed:
                raise _BodyStalled(f"the upload arrived at {received / elapsed:.0f} bytes a second, under this "
                                   f"server's minimum of {self.pace.min_bytes_per_s}; upload from a faster "
                                   "connection") from None
            body_done = msg["type"] != "http.request" or not msg.get("more_body", False)
            return msg

        try:
            if scope["path"].startswith("/v1/") and _has_body(scope):
                try:
                    await self.authenticate(scope)
                except ApiError as e:
                    if not exempt:  # read off unparsed (cheap), so that the client is not reset mid-send
                        await self._drain(scope, timed_receive)
                    return await self._refuse(scope, receive, send, e.status, e.code, e.message, e.headers)
            if exempt:
                return await self.app(scope, timed_receive, tracked_send)
            return await self._buffered(scope, timed_receive, tracked_send)
        except _BodyStalled as e:
            if not started:
                await self._refuse(scope, receive, send, 408, "body_stalled", str(e))

    async def _buffered(self, scope, receive, send):
        length = declared_length(scope)
        if length is not None and length > self.limit:
            return await self._too_large(scope, receive, send, f"is {length} bytes")
        chunks, size, more, shape = [], 0, True, JsonShape()
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            size += len(chunks[-1])
            if size > self.limit:
                return await self._too_large(scope, receive, send, "passed it while streaming in")
            shape.feed(chunks[-1])
            more = msg.get("more_body", False)
            if shape.keys > MAX_JSON_KEYS or shape.depth > MAX_JSON_DEPTH:
                if more:
                    await self._drain(scope, receive)
                return await self._refuse(scope, receive, send, 422, "invalid_request",
                                          f"the request body has over {MAX_JSON_KEYS} keys or nests over "
                                          f"{MAX_JSON_DEPTH} deep; a request to this API has at most {MAX_JSON_KEYS} "
                                          f"keys nested {MAX_JSON_DEPTH} deep (see /docs for its fields)")
        body, replayed = b"".join(chunks), False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        return await self.app(scope, replay, send)

    async def _drain(self, scope, receive) -> None:
        """The body read and dropped, up to the size cap (past it, or announcing more, the connection is cut)."""
        length = declared_length(scope)
        if length is not None and length > self.limit:
            return
        size, more = 0, True
        while more and size <= self.limit:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            size += len(msg.get("body", b""))
            more = msg.get("more_body", False)

    async def _too_large(self, scope, receive, send, what: str) -> None:
        await self._refuse(scope, receive, send, 413, "body_too_large",
                           f"the request body {what}, over this server's limit of {self.limit} bytes for a JSON "
                           "request (a camera path of the most cameras a render may have fits well within it); "
                           "send a shorter path")

    @staticmethod
    async def _refuse(scope, receive, send, status: int, code: str, message: str,
                      headers: dict[str, str] | None = None) -> None:
        # the unread body is not worth reading: the connection closes after the answer
        response = JSONResponse(error_body(code, message, None), status_code=status,
                                headers={**(headers or {}), "Connection": "close"})
        await response(scope, receive, send)
