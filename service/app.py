"""The FastAPI application: /v1 routers, health checks, one error shape, and the maintenance loop (re-queue
jobs of dead workers, deliver webhooks) running beside the API."""
from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException

from service.body_limit import BodyLimit, Pace
from service.deps import Context, authenticate_first
from service.downloads import IgnoreMalformedRange
from service.openapi import document_errors
from service.errors import (
    ApiError,
    api_error_handler,
    http_error_handler,
    unexpected_error_handler,
    validation_error_handler,
)
from service.routers import health, renders, scenes, session, usage, web
from service.settings import ApiSettings
from worker import maintenance
from worker.connection import connect
from worker.records import Records

DESCRIPTION = """Bullet-time shots from one moving camera. Upload a clip (`POST /v1/scenes`, the file as the
body), poll the scene until it is `ready`, then `POST /v1/scenes/{id}/renders` with a camera path or a preset
and download `video.mp4`. Send your API key in the `X-API-Key` header."""


# every Redis call of the API is bounded: the status routes and the auth dependency run on the event loop
REDIS_TIMEOUT_S = 5.0


def create_app(settings: ApiSettings) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        conn = connect(settings.redis_url, timeout_s=REDIS_TIMEOUT_S)
        storage = settings.worker.open_storage()
        app.state.ctx = Context(settings, conn, Records(conn), storage)
        storage.sweep_tmp()
        threads, stop = maintenance.start(conn, settings.worker.maintenance_interval_s,
                                           settings.allow_private_webhooks)
        try:
            yield
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=10)
            conn.close()

    # no 307 to a trailing-slash twin: it would point at whatever Host header the client sent
    app = FastAPI(title="BulletTime", version="1", description=DESCRIPTION, lifespan=lifespan,
                  redirect_slashes=False)
    app.add_exception_handler(ApiError, api_error_handler)
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(HTTPException, http_error_handler)
    app.add_exception_handler(Exception, unexpected_error_handler)
    routers = (health.router, scenes.router, renders.router, session.router, usage.router, web.router)
    for r in routers:
        document_errors(r.routes)
        app.include_router(r)
    app.state.routes = [route for r in routers for route in r.routes]  # the 405's Allow (errors.allowed_methods)
    app.mount("/web", web.static_files(), name="web")
    # the clip upload streams to disk under its own limit (service/uploads.py); every other body is capped
    pace = Pace(settings.body_stall_s, settings.body_deadline_s, settings.upload_min_bytes_per_s,
                settings.upload_grace_s)
    app.add_middleware(BodyLimit, limit=settings.max_json_bytes, pace=pace, authenticate=authenticate_first,
                       exempt=lambda scope: scope["method"] == "POST" and scope["path"] == scenes.UPLOAD_PATH)
    app.add_middleware(IgnoreMalformedRange)
    return app
