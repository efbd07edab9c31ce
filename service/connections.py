"""Connection-level limits of the API server, below HTTP routing: no client can hold the process's file
descriptors or its connections without sending a request.

uvicorn accepts every connection and waits on a request head forever; 20,100 half-sent heads exhausted the
process's 20,000 fds (every later accept failed, /healthz with it, and asyncio logged a traceback per try). Here:
- a cap on open connections, in total and per client address; one over it is answered 503 and closed at once
  (logged once per interval, not per connection);
- a deadline for each request head, from the connection's first byte wait or the previous response's end (a
  connection that sends nothing, half a head, or a header line every 10 s is answered 408 and closed);
- a cap on each header line and on the whole head, counted before the parser sees the bytes (one 64 MB header
  line took 4.2 s to parse, stalled every other connection as long, and 8 of them took the process to 637 MB):
  one over it is answered 431 and closed;
- the process's soft fd limit raised to its hard limit, and the total cap kept below it, so accept never fails.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import resource
import time
from collections import Counter
from dataclasses import dataclass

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
HEAD_TOO_LARGE = _plain("431 Request Header Fields Too Large", b'{"error":{"code":"headers_too_large","message":'
                        b'"a header line or the whole request head is longer than this server accepts; send '
                        b'shorter headers (large data goes in the body)"}}')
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
    """What one API process allows: connections in total and per client address, the head deadline, the longest
    header line and head (bytes)."""

    max_connections: int
    max_per_client: int
    head_timeout_s: float
    max_header_line_bytes: int
    max_head_bytes: int

    def shared(self, n: int) -> Limits:
        """Each of n processes' share of the connection caps (the head limits are per request)."""
        return dataclasses.replace(self, max_connections=math.ceil(self.max_connections / n),
                                   max_per_client=math.ceil(self.max_per_client / n))


class HeadSize:
    """The bytes of the request head arrived so far, and of its current line, fed in chunks as they come, so that
    the limits hold before the parser has the bytes. The request line is bounded by the head's limit only (a
    long URL gets the app's own answer); each header line by the line limit."""

    def __init__(self, max_line: int, max_head: int):
        self.max_line, self.max_head = max_line, max_head
        self.reset()

    def reset(self) -> None:
        self.head = self.line = self.lines = 0  # bytes of the head, of its current line; lines ended
        self._tail = b""  # the end of the previous chunk: a head's blank line may arrive split

    def feed(self, data: bytes) -> int | None:
        """How many bytes of `data` belong to the head (all, or up to its blank line); None past a limit."""
        end = (self._tail + data).find(b"\r\n\r\n")
        n = len(data) if end < 0 else end + 4 - len(self._tail)
        head = data[:n]
        self._tail = (self._tail + head)[-3:]
        self.head += n
        for piece in head.split(b"\n")[:-1]:  # the lines that end in this chunk
            if self.lines and self.line + len(piece) > self.max_line:
                return None
            self.line, self.lines = 0, self.lines + 1
        self.line += n - (head.rfind(b"\n") + 1)
        return n if self.head <= self.max_head and (not self.lines or self.line <= self.max_line) else None


class LogThrottle:
    """One log line per `every_s` at most for an event that may come by the thousand (a flood of refused
    connections or malformed requests): `event` -> None while quiet, else (events, seconds they came over)."""

    def __init__(self, every_s: float = LOG_EVERY_S):
        self.every_s = every_s
        self._count, self._since, self._logged_at = 0, 0.0, None

    def event(self) -> tuple[int, float] | None:
        now = time.monotonic()
        if self._count == 0:
            self._since = now
        self._count += 1
        if self._logged_at is not None and now - self._logged_at < self.every_s:
            return None
        seen = self._count, now - self._since
        self._count, self._logged_at = 0, now
        return seen


MALFORMED = "Invalid HTTP request received."  # what uvicorn's protocols log for each request they cannot parse


class _ThrottledProtocolLog:
    """uvicorn's protocol logger with its line per malformed request throttled (`LogThrottle`)."""

    def __init__(self, logger: logging.Logger, throttle: LogThrottle):
        self._logger, self._throttle = logger, throttle

    def warning(self, msg, *args, **kwargs) -> None:
        if msg != MALFORMED:
            self._logger.warning(msg, *args, **kwargs)
        elif (seen := self._throttle.event()) is not None:
            self._logger.warning("%d malformed HTTP request(s) answered 400 over %.0f s", *seen)

    def __getattr__(self, name):
        return getattr(self._logger, name)


class Guard:
    """The open connections, counted in total and per client address; refusals and malformed requests logged
    once per interval."""

    def __init__(self, limits: Limits):
        self.limits = limits
        self.per_client: Counter[str] = Counter()
        self.total = 0
        self._refusals = LogThrottle()
        self.protocol_log = _ThrottledProtocolLog(logging.getLogger("uvicorn.error"), LogThrottle())

    def admit(self, client: str) -> bool:
        if self.total >= self.limits.max_connections or self.per_client[client] >= self.limits.max_per_client:
            if (seen := self._refusals.event()) is not None:
                log.warning("refused %d connection(s) over the limits over %.0f s (%d open, %d from %s; limits %d in "
                            "all, %d per address)", seen[0], seen[1], self.total, self.per_client[client], client,
                            self.limits.max_connections, self.limits.max_per_client)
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


def guarded_protocol(guard: Guard) -> type:
    """uvicorn's HTTP protocol, httptools (as uvicorn's own "auto" picks where it is installed, as the project
    pins it), with `guard`'s caps, head deadline and head size limits (module docstring)."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as base

    class GuardedProtocol(base):
        _admitted = False
        _head_timer = None
        _lingering = False
        _head_size = None
        _in_head = True  # the parser waits for a request head (not inside a body, even one answered early)

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.logger = guard.protocol_log

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._peer = self.client[0] if self.client else "?"
            if not guard.admit(self._peer):
                transport.write(BUSY)
                transport.close()
                return
            self._admitted = True
            self._head_size = HeadSize(guard.limits.max_header_line_bytes, guard.limits.max_head_bytes)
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
            if self._in_head and self._head_size.feed(data) is None:
                self._refuse(HEAD_TOO_LARGE)
                return
            super().data_received(data)
            if _request_in_progress(self):  # its head has arrived: the app and the body limits take over
                self._stop_head_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()  # may start a pipelined request at once
            if not self.transport.is_closing() and not _request_in_progress(self):
                self._await_head()  # kept alive: the next head has its own deadline

        def on_headers_complete(self) -> None:  # the parser's callbacks, as the bytes are parsed
            self._in_head = False
            super().on_headers_complete()

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._in_head = True
            self._head_size.reset()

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
            self._refuse(HEAD_TIMEOUT)

        def _refuse(self, response: bytes) -> None:
            self._stop_head_timer()
            self.transport.write(response)
            if not self.transport.can_write_eof():
                self.transport.close()
                return
            # a lingering close: our side ends at once, what still comes is read and dropped for a moment,
            # so that a client still sending gets the answer, not a reset that would discard it
            self.transport.write_eof()
            self._lingering = True
            self.loop.call_later(LINGER_S, self.transport.close)

    return GuardedProtocol


def server_config(app, host: str, port: int, limits: Limits, keep_alive_s: float, graceful_shutdown_s: float,
                  trusted_proxies: str = ""):
    """The uvicorn.Config the API serves with: the guarded protocol, the total cap kept under the fd limit, the
    forwarded headers believed from `trusted_proxies` only (uvicorn's default believes 127.0.0.1's)."""
    import uvicorn

    fds = raise_fd_limit()
    limits = dataclasses.replace(limits, max_connections=min(limits.max_connections, max(fds - RESERVED_FDS, 16)))
    trusted = trusted_proxies.strip()
    return uvicorn.Config(app, host=host, port=port, log_level="info", http=guarded_protocol(Guard(limits)),
                          loop="auto", timeout_keep_alive=keep_alive_s, timeout_graceful_shutdown=graceful_shutdown_s,
                          proxy_headers=bool(trusted), forwarded_allow_ips=trusted or None)
