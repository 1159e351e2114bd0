"""Assembles the FastAPI app; the lifespan loads the backends (never at import)."""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from services.strategy import errors
from services.strategy.config import StrategySettings
from services.strategy.engine import StrategyEngine
from services.strategy.middleware import BodySizeLimit
from services.strategy.routes import health, metrics, strategy


def create_app(
    settings: StrategySettings | None = None, engine: StrategyEngine | None = None, http: Any = None
) -> FastAPI:
    """The strategy service app; pass ``engine`` to share it with the Zenoh node."""
    settings = settings or StrategySettings()
    engine = engine or StrategyEngine(settings, http=http)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await engine.start()
        try:
            yield
        finally:
            await engine.stop()

    app = FastAPI(
        title="EAMP strategy service",
        version="1",
        description="Picks one strategy s in S (eq. 9) from an image and the ego state.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.engine = engine
    errors.install(app)
    app.include_router(strategy.router)
    app.include_router(health.router)
    app.include_router(metrics.router)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    if settings.api_token is None:
        app.openapi = lambda: _without_security(app)  # type: ignore[method-assign]
    return app


def _without_security(app: FastAPI) -> dict[str, Any]:
    """The spec of a service with no token: its routes ask for none (the scheme stays listed,
    and the 401s are documented for when one is set)."""
    if app.openapi_schema is None:
        schema = FastAPI.openapi(app)
        for ops in schema["paths"].values():
            for op in ops.values():
                op.pop("security", None)
    return app.openapi_schema
