"""/v1/usage: what the caller's tenant keeps in storage and runs, against its limits."""
from __future__ import annotations

from service import resources
from service.deps import CallerDep, CtxDep
from service.routers import ReadRouter
from service.schemas import UsageView

router = ReadRouter(prefix="/v1/usage", tags=["usage"])


@router.get("", response_model=UsageView, summary="your stored bytes and active jobs, and their limits")
def get_usage(ctx: CtxDep, caller: CallerDep):
    return resources.usage(ctx, caller)
