"""``GET /healthz`` (the process answers) and ``GET /readyz`` (the selected backend is loaded)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from services.strategy.deps import get_engine
from services.strategy.engine import StrategyEngine

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz")
async def readyz(engine: StrategyEngine = Depends(get_engine)) -> JSONResponse:
    info = engine.readiness()
    return JSONResponse(info, status_code=200 if info["ready"] else 503)
