"""Exception -> HTTP mapping: every error body is ``{"detail": "<what is wrong>"}``."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from services.strategy.backends import BackendNotLoadedError, UnknownBackendError
from services.strategy.engine import AnswerFailedError
from services.strategy.images import ImageError

log = logging.getLogger("eamp.strategy.http")


def _describe(errors: list[dict]) -> str:
    parts = []
    for e in errors[:10]:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body") or "body"
        msg = e.get("msg", "invalid")
        if e.get("type") == "missing":
            msg = "missing field"
        parts.append(f"{loc}: {msg}")
    more = f" (+{len(errors) - 10} more)" if len(errors) > 10 else ""
    return "invalid request: " + "; ".join(parts) + more


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in exc.errors()]
        return JSONResponse({"detail": _describe(errors), "errors": errors}, status_code=422)

    @app.exception_handler(ImageError)
    async def _image(_: Request, exc: ImageError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(UnknownBackendError)
    async def _unknown(_: Request, exc: UnknownBackendError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(BackendNotLoadedError)
    async def _not_loaded(_: Request, exc: BackendNotLoadedError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(AnswerFailedError)
    async def _failed(_: Request, exc: AnswerFailedError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=502)
