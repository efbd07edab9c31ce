"""Liveness and readiness, without an API key (for load balancers and orchestrators)."""
from __future__ import annotations


import redis
from fastapi.responses import JSONResponse
from rq import Worker

from service.deps import CtxDep
from service.routers import ReadRouter

router = ReadRouter(tags=["health"])


@router.get("/healthz", summary="the process is up")
def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="Redis answers and the storage is writable (workers are counted, not required)",
            responses={503: {"description": "not ready: `checks` says which part failed"}})
def readyz(ctx: CtxDep):
    checks: dict = {}
    try:
        ctx.conn.ping()
        checks["redis"] = "ok"
        checks["workers"] = Worker.count(connection=ctx.conn)
    except redis.RedisError as e:
        checks["redis"] = f"unreachable: {e}"
    checks["storage"] = ctx.storage.check()
    ok = checks["redis"] == "ok" and checks["storage"] == "ok"
    return JSONResponse({"status": "ready" if ok else "not_ready", "checks": checks}, status_code=200 if ok else 503)
