"""The studio web page: `/` and its static files under /web (plain ES modules, three.js vendored)."""
from __future__ import annotations

from pathlib import Path

from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from service.routers import ReadRouter

WEB_DIR = Path(__file__).resolve().parents[1] / "web"
# The page keeps the API key in localStorage: allow no script, style or connection that is not our own (blob: media
# is the studio's own clip, shown from its disk to box the subject before it is uploaded).
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; "
       "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'")

router = ReadRouter(include_in_schema=False)


@router.get("/")
def index() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html", media_type="text/html",
                        headers={"Cache-Control": "no-cache", "Content-Security-Policy": CSP})


@router.get("/favicon.ico")
def favicon() -> FileResponse:
    # an SVG under the name browsers ask for unprompted: they all read it by its media type
    return FileResponse(WEB_DIR / "favicon.svg", media_type="image/svg+xml",
                        headers={"Cache-Control": "max-age=86400"})


def static_files() -> StaticFiles:
    return StaticFiles(directory=WEB_DIR)
