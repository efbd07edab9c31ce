"""Receiving an upload: the raw request body streamed to a temp file under the storage root (never held in
memory), with the size limit enforced while it arrives, then checked for what it claims to be."""
from __future__ import annotations

import errno
import hashlib
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from fastapi import Request
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from service.body_limit import declared_length
from service.errors import ApiError
from worker import archives

VIDEO_HINT = "upload an mp4, mov, mkv, webm or avi clip, or a .zip of frames with transforms.json / poses_bounds.npy"


@dataclass
class Upload:
    path: Path  # the temp file; the caller moves it into place or deletes it
    size: int
    sha256: str
    kind: str  # "video" or "capture" (frames plus poses, zipped)
    ext: str
    content_type: str
    duration_s: float | None = None  # a clip's length, as its container says (None: a zip, or not said)


def _sniff(head: bytes) -> tuple[str, str] | None:
    """(kind, extension) from a file's first bytes, or None when it is neither a video container nor a zip."""
    if head[4:8] == b"ftyp":
        return ("video", ".mov") if head[8:10] == b"qt" else ("video", ".mp4")
    if head[:4] == b"\x1a\x45\xdf\xa3":
        return "video", ".mkv"
    if head[:4] == b"RIFF" and head[8:12] == b"AVI ":
        return "video", ".avi"
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "capture", ".zip"
    return None


NO_VIDEO = "the file has no video stream"
# what ffmpeg says of a damaged stream; a clean one says nothing at `-v error`
_DAMAGE = ("partial file", "Invalid data", "moov atom not found", "Truncat", "Invalid NAL", "Error splitting",
           "Decoding error", "received no packets")


def _probe_video(path: Path) -> str | None:
    """None when ffmpeg reads every packet of the first video stream cleanly and decodes its last seconds,
    else what is wrong. Copying the packets finds a cut-off mdat; decoding the tail finds a moov-first file
    missing its last bytes, which copies cleanly (decoding the whole clip would take minutes for a long one)."""
    import imageio_ffmpeg

    ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
    for pass_args in (["-i", str(path), "-map", "0:v:0", "-c", "copy"],
                      ["-sseof", "-3", "-i", str(path), "-map", "0:v:0"]):
        try:
            p = subprocess.run([ffmpeg, "-v", "error", "-nostdin", *pass_args, "-f", "null", "-"],
                               capture_output=True, text=True, timeout=120, check=False)
        except subprocess.TimeoutExpired:
            return "reading the clip took over 2 minutes"
        err = p.stderr.strip()
        if "matches no streams" in err or "'0:v:0' for option 'map'" in err:
            return NO_VIDEO
        if p.returncode != 0 or any(s in err for s in _DAMAGE):
            # ffmpeg prefixes lines with "[demuxer @ 0x...]": keep what it says, not where
            first = next(ln for ln in err.splitlines() if ln.strip()) if err else ""
            return re.sub(r"^(\[[^\]]*\]\s*)+", "", first) if first else f"ffmpeg exited with {p.returncode}"
    return None


def _duration_s(path: Path) -> float | None:
    """The clip's length from its container (ffmpeg's "Duration:" line), None where it does not say."""
    import imageio_ffmpeg

    p = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", str(path)],
                       capture_output=True, text=True, timeout=60, check=False)
    m = re.search(r"Duration: (\d+):(\d\d):(\d\d(?:\.\d+)?)", p.stderr)
    return int(m[1]) * 3600 + int(m[2]) * 60 + float(m[3]) if m else None


def _disk_full() -> ApiError:
    return ApiError(507, "insufficient_storage", "the server's disk has no room for this upload; try again "
                    "later, and tell the server's administrator if it persists")


async def receive(request: Request, tmp: Path, max_bytes: int) -> Upload:
    """Stream the body to `tmp` and check it; raises ApiError (400, 413, 415, 507) and leaves no file behind."""
    length = declared_length(request.scope)
    if length is not None and length > max_bytes:
        raise ApiError(413, "upload_too_large", f"the upload is {length} bytes, over this server's limit of "
                       f"{max_bytes} bytes; trim the clip (or lower its resolution) and upload again")
    if length is not None and shutil.disk_usage(tmp.parent).free < length + archives.DISK_MARGIN_BYTES:
        raise _disk_full()
    digest, size = hashlib.sha256(), 0
    try:
        # plain file writes: local-disk chunks are brief, and a thread hop per chunk would cost more
        with open(tmp, "wb") as f:  # noqa: ASYNC230
            async for chunk in request.stream():
                size += len(chunk)
                if size > max_bytes:
                    raise ApiError(413, "upload_too_large", f"the upload passed this server's limit of {max_bytes} "
                                   "bytes; trim the clip (or lower its resolution) and upload again")
                digest.update(chunk)
                f.write(chunk)
        if size == 0:
            raise ApiError(400, "empty_upload", f"the request body is empty; send the file itself as the body "
                           f"(e.g. curl --data-binary @clip.mp4); {VIDEO_HINT}")
        if length is not None and size != length:
            raise ApiError(400, "truncated_upload", f"received {size} of the {length} bytes announced; upload "
                           "the file again")
        with open(tmp, "rb") as f:  # noqa: ASYNC230
            kind = _sniff(f.read(16))
        if kind is None:
            raise ApiError(415, "not_a_video", f"the upload is not a video container or a zip; {VIDEO_HINT}")
        if kind[0] == "video":
            problem = await run_in_threadpool(_probe_video, tmp)
            if problem == NO_VIDEO:
                raise ApiError(400, "no_video_stream", f"{NO_VIDEO} (audio only?): upload the clip with its "
                               "picture; " + VIDEO_HINT)
            if problem:
                raise ApiError(400, "unreadable_video", f"the clip cannot be read to its end ({problem}); it may be "
                               "truncated or corrupt: export or copy it again and upload the whole file")
            duration = await run_in_threadpool(_duration_s, tmp)
        else:
            try:
                await run_in_threadpool(archives.check, tmp)
            except archives.ArchiveProblem as e:
                raise ApiError(413 if e.code == "archive_too_large" else 400, e.code, str(e)) from None
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.errno == errno.ENOSPC:
            raise _disk_full() from None
        raise
    except ClientDisconnect:
        tmp.unlink(missing_ok=True)
        raise ApiError(400, "truncated_upload", "the connection closed before the upload finished; upload the "
                       "file again") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return Upload(tmp, size, digest.hexdigest(), kind[0], kind[1], request.headers.get("content-type", ""),
                  duration if kind[0] == "video" else None)
