"""``GET /metrics``: Prometheus text format from this instance's registry."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.strategy.deps import UNAUTHORIZED, get_engine, require_token
from services.strategy.engine import StrategyEngine

router = APIRouter(tags=["metrics"], dependencies=[Depends(require_token)], responses=UNAUTHORIZED)


# response_class=Response: no JSON media type of its own, so the spec says text/plain for
# the 200 and keeps the errors' JSON bodies as application/json
@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {
            "description": "Prometheus text format",
            "content": {"text/plain": {"schema": {"type": "string"}}},
        }
    },
)
async def metrics(engine: StrategyEngine = Depends(get_engine)) -> Response:
    return Response(generate_latest(engine.metrics.registry), media_type=CONTENT_TYPE_LATEST)
