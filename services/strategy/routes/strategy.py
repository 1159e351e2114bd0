"""``POST /v1/strategy``, ``GET /v1/strategies`` and ``GET /v1/backends``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Response

from services.strategy.backends import StrategyInput, known_backends
from services.strategy.config import StrategySettings
from services.strategy.deps import UNAUTHORIZED, get_engine, get_settings, require_token
from services.strategy.engine import StrategyEngine
from services.strategy.images import SizeLimits, check_clip, decode_b64, decode_image
from services.strategy.schemas import (
    ErrorBody,
    StrategyInfo,
    StrategyRequest,
    StrategyResponse,
    StrategySet,
    ValidationErrorBody,
)
from services.strategy.strategies import strategy_table

router = APIRouter(
    prefix="/v1", tags=["strategy"], dependencies=[Depends(require_token)], responses=UNAUTHORIZED
)

_INLINE_DECODE_BYTES = 256 * 1024  # bigger payloads decode on a worker thread


def _inputs(req: StrategyRequest, limits: SizeLimits) -> StrategyInput:
    image = decode_image(decode_b64(req.image_b64, "image_b64"), "image_b64", limits)
    clip = [
        decode_image(decode_b64(c, f"clip_b64[{i}]"), f"clip_b64[{i}]", limits)
        for i, c in enumerate(req.clip_b64)
    ]
    check_clip(image, clip, "clip_b64")
    return StrategyInput(
        image=image,
        ego=req.ego,
        clip=tuple(clip),
        description=req.description,
        objects=req.objects,
    )


@router.post(
    "/strategy",
    response_model=StrategyResponse,
    responses={
        400: {"model": ErrorBody, "description": "bad image or unknown backend"},
        413: {"model": ErrorBody, "description": "body over the size limit"},
        422: {"model": ValidationErrorBody, "description": "missing or invalid field"},
        502: {"model": ErrorBody, "description": "backend and fallback gave no valid answer"},
        503: {"model": ErrorBody, "description": "backend not loaded (e.g. no student)"},
    },
)
async def decide_strategy(
    req: StrategyRequest,
    engine: StrategyEngine = Depends(get_engine),
    settings: StrategySettings = Depends(get_settings),
) -> Response:
    """Pick one strategy s in S for the image and ego state (eq. 9)."""
    limits = SizeLimits(settings.image_min_px, settings.image_max_px)
    size = len(req.image_b64) + sum(len(c) for c in req.clip_b64)
    if size > _INLINE_DECODE_BYTES:
        inp = await asyncio.to_thread(_inputs, req, limits)
    else:
        inp = _inputs(req, limits)
    out = await engine.decide(inp, backend=req.backend, source="rest")
    a = out.answer
    resp = StrategyResponse(
        strategy=a.strategy,
        confidence=a.confidence,
        rationale=a.rationale,
        backend=out.backend,
        model=a.model,
        latency_ms=round(out.latency_ms, 3),
        compute_ms=round(out.compute_ms, 3),
        requested_backend=out.requested,
        fallback=out.fallback,
        probabilities=a.probabilities,
    )
    # already validated: serialise once instead of re-validating through response_model
    return Response(resp.model_dump_json(), media_type="application/json")


@router.get("/strategies", response_model=StrategySet)
async def list_strategies(settings: StrategySettings = Depends(get_settings)) -> StrategySet:
    """The strategy set S with what each MPC template means."""
    rows = strategy_table(settings.templates_path)
    return StrategySet(strategies=[StrategyInfo(**r) for r in rows])


@router.get("/backends")
async def list_backends(engine: StrategyEngine = Depends(get_engine)) -> dict:
    """Known backend names and the state of the loaded ones, with what their answers'
    last failure was while they fail (``last_failure``)."""
    loaded = []
    for b in engine.backends.values():
        n, last = engine.failures(b.name)
        loaded.append({**b.status(), "failed_in_a_row": n, "last_failure": last})
    return {
        "selected": engine.settings.backend,
        "fallback": engine.settings.fallback,
        "known": known_backends(),
        "loaded": loaded,
    }
