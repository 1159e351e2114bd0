"""FastAPI dependencies: settings, the engine, and the optional bearer-token check.

All are ``async def``: FastAPI runs plain ``def`` dependencies on a thread pool, a hop per
dependency per request that costs more than the work they do.
"""

from __future__ import annotations

import secrets

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.strategy.config import StrategySettings
from services.strategy.engine import StrategyEngine
from services.strategy.schemas import ErrorBody

# for the routers behind require_token: their spec documents the 401 they answer with a token set
UNAUTHORIZED: dict = {
    401: {
        "model": ErrorBody,
        "description": "EAMP_API_TOKEN is set and the bearer token is missing or wrong",
    }
}

_bearer = HTTPBearer(auto_error=False, description="EAMP_API_TOKEN, when the service sets one")


async def get_settings(request: Request) -> StrategySettings:
    return request.app.state.settings


async def get_engine(request: Request) -> StrategyEngine:
    return request.app.state.engine


async def require_token(
    settings: StrategySettings = Depends(get_settings),
    creds: HTTPAuthorizationCredentials | None = Depends(_bearer),
) -> None:
    """No-op without a configured token; otherwise 401 unless the bearer token matches."""
    token = settings.api_token
    if token is None:
        return
    if creds is None or creds.scheme.lower() != "bearer":
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <EAMP_API_TOKEN>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not secrets.compare_digest(creds.credentials.encode(), token.get_secret_value().encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "invalid bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )
