"""Exception -> HTTP mapping: every error body is ``{"detail": "<what is wrong>"}``."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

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


def _rejected(request: Request, reason: str) -> None:
    engine = getattr(request.app.state, "engine", None)
    if engine is not None:
        engine.metrics.rejected.labels(source="rest", reason=reason).inc()


def _not_json(request: Request) -> str:
    """Why a body that is not a JSON object was sent, when its content type says so."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype in ("application/json", ""):
        return ""
    return f" (the body was sent as {ctype}; send JSON with Content-Type: application/json)"


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in exc.errors()]
        _rejected(request, "request")
        detail = _describe(errors)
        if any(tuple(e.get("loc", ())) == ("body",) for e in errors):
            detail += _not_json(request)
        return JSONResponse({"detail": detail, "errors": errors}, status_code=422)

    @app.exception_handler(HTTPException)
    async def _http(request: Request, exc: HTTPException) -> JSONResponse:
        detail = exc.detail
        if exc.status_code == 400 and detail == "There was an error parsing the body":
            # FastAPI's words for a body json.loads refused (bad UTF-8, too deeply nested)
            _rejected(request, "request")
            detail = "the body is not a JSON document that can be parsed (UTF-8, nesting)"
        return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(ImageError)
    async def _image(request: Request, exc: ImageError) -> JSONResponse:
        _rejected(request, "image")
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(UnknownBackendError)
    async def _unknown(request: Request, exc: UnknownBackendError) -> JSONResponse:
        _rejected(request, "backend")
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(BackendNotLoadedError)
    async def _not_loaded(request: Request, exc: BackendNotLoadedError) -> JSONResponse:
        _rejected(request, "backend")
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(AnswerFailedError)
    async def _failed(_: Request, exc: AnswerFailedError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=502)
