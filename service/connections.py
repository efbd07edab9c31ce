"""Connection-level limits of the API server, below HTTP routing: no client can hold the process's file
descriptors or its connections without sending a request.

uvicorn accepts every connection and waits on a request head forever; 20,100 half-sent heads exhausted the
process's 20,000 fds (every later accept failed, /healthz with it, and asyncio logged a traceback per try). Here:
- a cap on open connections, in total and per client address; one over it is answered 503 and closed at once
  (logged once per interval, not per connection);
- a deadline for each request head, from the connection's first byte wait or the previous response's end (a
  connection that sends nothing, half a head, or a header line every 10 s is answered 408 and closed);
- the process's soft fd limit raised to its hard limit, and the total cap kept below it, so accept never fails.
"""
from __future__ import annotations

import logging
import resource
import time
from collections import Counter
from dataclasses import dataclass

from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("bullettime.api")

# fds the process keeps for itself beside its clients' connections: Redis, files being read and written, pipes
RESERVED_FDS = 512
LOG_EVERY_S = 10.0
LINGER_S = 2.0  # how long a timed-out connection is read from (and dropped) after its 408


def _plain(status: str, body: bytes) -> bytes:
    """A whole HTTP/1.1 response that closes the connection (written before or without any request)."""
    return (f"HTTP/1.1 {status}\r\ncontent-type: application/json\r\nconnection: close\r\n"
            f"content-length: {len(body)}\r\n").encode() + (b"retry-after: 5\r\n" if status.startswith("503")
                                                            else b"") + b"\r\n" + body


BUSY = _plain("503 Service Unavailable", b'{"error":{"code":"too_many_connections","message":"this server holds as '
              b'many connections as it allows (from your address, or in all); close idle ones and retry in a few '
              b'seconds"}}')
HEAD_TIMEOUT = _plain("408 Request Timeout", b'{"error":{"code":"request_timeout","message":"the request head '
                      b'(request line and headers) did not arrive in time; send it at once"}}')


def raise_fd_limit() -> int:
    """The soft RLIMIT_NOFILE raised to the hard one; returns the limit now in force."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            pass
    return soft


@dataclass
class Limits:
    """What one API process allows: connections in total and per client address, and the head deadline."""

    max_connections: int
    max_per_client: int
    head_timeout_s: float


class Guard:
    """The open connections, counted in total and per client address; refusals logged once per interval."""

    def __init__(self, limits: Limits):
        self.limits = limits
        self.per_client: Counter[str] = Counter()
        self.total = 0
        self._refused = 0
        self._logged_at = 0.0

    def admit(self, client: str) -> bool:
        if self.total >= self.limits.max_connections or self.per_client[client] >= self.limits.max_per_client:
            self._refused += 1
            now = time.monotonic()
            if now - self._logged_at >= LOG_EVERY_S:
                log.warning("refused %d connection(s) over the limits (%d open, %d from %s; limits %d in all, %d "
                            "per address) in the last %.0f s", self._refused, self.total, self.per_client[client],
                            client, self.limits.max_connections, self.limits.max_per_client,
                            min(now - self._logged_at, LOG_EVERY_S * 1000))
                self._refused, self._logged_at = 0, now
            return False
        self.total += 1
        self.per_client[client] += 1
        return True

    def release(self, client: str) -> None:
        self.total -= 1
        self.per_client[client] -= 1
        if self.per_client[client] <= 0:
            del self.per_client[client]


def _request_in_progress(protocol) -> bool:
    """Whether a request's head has arrived and its response is not complete (uvicorn's protocols alike)."""
    return protocol.cycle is not None and not protocol.cycle.response_complete


def guarded_protocol(guard: Guard, base: type | None = None) -> type:
    """uvicorn's HTTP protocol (httptools where installed, as uvicorn's own "auto" picks, else h11) with `guard`'s
    caps and head deadline (module docstring)."""
    if base is None:
        try:
            from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as base
        except ImportError:
            base = H11Protocol

    class GuardedProtocol(base):
        _admitted = False
        _head_timer = None
        _lingering = False

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._peer = self.client[0] if self.client else "?"
            if not guard.admit(self._peer):
                transport.write(BUSY)
                transport.close()
                return
            self._admitted = True
            self._await_head()

        def connection_lost(self, exc) -> None:
            self._stop_head_timer()
            if self._admitted:
                self._admitted = False
                guard.release(self._peer)
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if not self._admitted or self._lingering:
                return
            super().data_received(data)
            if _request_in_progress(self):  # its head has arrived: the app and the body limits take over
                self._stop_head_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()  # may start a pipelined request at once
            if not self.transport.is_closing() and not _request_in_progress(self):
                self._await_head()  # kept alive: the next head has its own deadline

        def _await_head(self) -> None:
            self._stop_head_timer()
            self._head_timer = self.loop.call_later(guard.limits.head_timeout_s, self._head_timed_out)

        def _stop_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if self.transport.is_closing() or _request_in_progress(self):
                return
            self.transport.write(HEAD_TIMEOUT)
            if not self.transport.can_write_eof():
                self.transport.close()
                return
            # a lingering close: our side ends at once, what still comes is read and dropped for a moment,
            # so that a client still sending gets the 408, not a reset that would discard it
            self.transport.write_eof()
            self._lingering = True
            self.loop.call_later(LINGER_S, self.transport.close)

    return GuardedProtocol


def server_config(app, host: str, port: int, limits: Limits, keep_alive_s: float, graceful_shutdown_s: float):
    """The uvicorn.Config the API serves with: the guarded protocol, the total cap kept under the fd limit."""
    import uvicorn

    fds = raise_fd_limit()
    limits = Limits(min(limits.max_connections, max(fds - RESERVED_FDS, 16)), limits.max_per_client,
                    limits.head_timeout_s)
    return uvicorn.Config(app, host=host, port=port, log_level="info", http=guarded_protocol(Guard(limits)),
                          loop="auto", timeout_keep_alive=keep_alive_s, timeout_graceful_shutdown=graceful_shutdown_s)
