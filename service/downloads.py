"""A stored file as an HTTP response: from a storage folder as a file (Starlette answers Range itself), from a
bucket streamed through the API with one byte range (the page's video seeks; its CSP allows no other origin)."""
from __future__ import annotations

import re
from collections.abc import Callable
from typing import NamedTuple

from fastapi import Request, Response
from fastapi.responses import FileResponse, StreamingResponse

from service.errors import ApiError
from worker.storage import Storage


class Stored(NamedTuple):
    """A stored file to send, and the error to answer when it is not there (made only then)."""

    key: str
    missing: Callable[[], ApiError]

_RANGE = re.compile(r"bytes=(\d*)-(\d*)$")


def byte_range(header: str | None, size: int) -> tuple[int, int] | None | bool:
    """(start, end) inclusive for a single-range `Range` header; None without one (the whole file); False when
    it cannot be satisfied (416)."""
    if not header:
        return None
    m = _RANGE.match(header.strip())
    if not m or not (m[1] or m[2]):
        return None  # several ranges or another unit: RFC 9110 lets a server send the whole file
    if not m[1]:  # a suffix: the last N bytes
        n = int(m[2])
        return (max(size - n, 0), size - 1) if n > 0 and size > 0 else False
    start = int(m[1])
    end = min(int(m[2]), size - 1) if m[2] else size - 1
    return (start, end) if start <= end and start < size else False


_RANGES = re.compile(r"\s*bytes\s*=\s*(\d*\s*-\s*\d*)(\s*,\s*\d*\s*-\s*\d*)*\s*", re.IGNORECASE)


def well_formed_range(header: str) -> bool:
    """Whether a Range header is RFC 9110's byte-ranges syntax with no backwards range."""
    if not _RANGES.fullmatch(header):
        return False
    specs = [p.split("-") for p in header.split("=", 1)[1].split(",")]
    return all((a.strip() or b.strip()) and (not a.strip() or not b.strip() or int(a) <= int(b)) for a, b in specs)


class IgnoreMalformedRange:
    """ASGI middleware: a malformed Range header is dropped, so the whole file is sent, as RFC 9110 says a server
    does (Starlette's file responses answer it with a plain-text 400, outside the API's error shape)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            headers = scope["headers"]
            bad = [v for k, v in headers if k == b"range" and not well_formed_range(v.decode("latin-1"))]
            if bad:
                scope = {**scope, "headers": [(k, v) for k, v in headers if k != b"range"]}
        await self.app(scope, receive, send)


def stored_file(storage: Storage, stored: Stored, request: Request, media_type: str,
                headers: dict[str, str] | None = None, filename: str | None = None) -> Response:
    """The file, looked up once: its absence is `stored.missing()`, raised here for every route."""
    key = stored.key
    path = storage.local_file(key)
    if path is not None:
        return FileResponse(path, media_type=media_type, headers=headers, filename=filename)
    size = storage.size(key)
    if size is None:
        raise stored.missing()
    h = {"Accept-Ranges": "bytes", **(headers or {})}
    if filename:
        h["Content-Disposition"] = f'attachment; filename="{filename}"'
    rng = byte_range(request.headers.get("range"), size)
    if rng is False:
        return Response(status_code=416, headers=h | {"Content-Range": f"bytes */{size}"})
    start, end = rng or (0, size - 1)
    status = 206 if rng else 200
    h["Content-Length"] = str(end - start + 1)
    if rng:
        h["Content-Range"] = f"bytes {start}-{end}/{size}"
    if request.method == "HEAD" or size == 0:
        return Response(status_code=status, headers=h, media_type=media_type)
    return StreamingResponse(storage.read_range(key, start, end), status_code=status, headers=h,
                             media_type=media_type)


def stored_files(storage: Storage, keys: list[str], sizes: list[int], request: Request, media_type: str,
                 headers: dict[str, str]) -> Response:
    """Stored files of known sizes sent back to back as one body (no Range: a whole small payload)."""
    h = {"Content-Length": str(sum(sizes)), **headers}
    if request.method == "HEAD":
        return Response(headers=h, media_type=media_type)
    chunks = (c for key, size in zip(keys, sizes) if size for c in storage.read_range(key, 0, size - 1))
    return StreamingResponse(chunks, headers=h, media_type=media_type)
