"""``GET /healthz`` (the process answers) and ``GET /readyz`` (the selected backend is loaded)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from services.strategy.deps import get_engine
from services.strategy.engine import StrategyEngine
from services.strategy.schemas import Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get(
    "/readyz",
    responses={
        200: {"model": Readiness, "description": "the selected backend is loaded"},
        503: {"model": Readiness, "description": "not ready: the body's reason says why"},
    },
)
async def readyz(engine: StrategyEngine = Depends(get_engine)) -> JSONResponse:
    info = engine.readiness()
    return JSONResponse(info, status_code=200 if info["ready"] else 503)
