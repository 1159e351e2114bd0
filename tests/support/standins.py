"""Local stand-ins for the cloud VLM APIs we cannot reach here: real HTTP servers (FastAPI on real
uvicorn, in a background thread on 127.0.0.1, free port) that speak the OpenAI chat-completions
and Gemini generateContent APIs, with scriptable replies and a record of what clients sent.

Script replies with `push(Reply...)` (consumed in order), `default` (when the script is empty)
or `responder` (a function of the recorded request, e.g. to answer from the prompt).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import itertools
import json
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse, Response

HANG_S = 60.0


@dataclass(frozen=True)
class Reply:
    """One scripted answer. `kind`: answer | status | garbage | malformed | empty | hang |
    refusal; an answer's `finish` is the API's finish reason (None: a normal stop)."""

    kind: str = "answer"
    text: str = "ok"
    status: int = 200
    delay_s: float = 0.0
    body: str | None = None
    finish: str | None = None
    headers: tuple[tuple[str, str], ...] = ()
    code: str | None = None  # the error body's code (OpenAI's e.g. "insufficient_quota")
    retry_delay: str | None = None  # Gemini's RetryInfo.retryDelay in the error body, e.g. "58s"

    @classmethod
    def answer(cls, text: str, delay_s: float = 0.0) -> Reply:
        """A well-formed success whose model text is `text`."""
        return cls("answer", text=text, delay_s=delay_s)

    @classmethod
    def error(
        cls,
        status: int,
        body: str | None = None,
        delay_s: float = 0.0,
        *,
        headers: dict[str, str] | None = None,
        code: str | None = None,
        retry_delay: str | None = None,
    ) -> Reply:
        """An HTTP error in the API's own error format (or `body` verbatim), with `headers`
        (e.g. Retry-After) and the body's `code` or Gemini `retry_delay` detail."""
        return cls(
            "status",
            status=status,
            body=body,
            delay_s=delay_s,
            headers=tuple((headers or {}).items()),
            code=code,
            retry_delay=retry_delay,
        )

    @classmethod
    def finished(cls, finish: str, text: str = "") -> Reply:
        """A 2xx answer that ended for `finish` (OpenAI: length, content_filter; Gemini:
        MAX_TOKENS, SAFETY, RECITATION), with the `text` that came (none: no content)."""
        return cls("answer", text=text, finish=finish)

    @classmethod
    def refusal(cls, text: str = "I can't help with that.") -> Reply:
        """OpenAI: `content` null and the model's `refusal` text."""
        return cls("refusal", text=text)

    @classmethod
    def garbage(cls, body: str = "<html>502 Bad Gateway</html>", status: int = 200) -> Reply:
        """A 2xx whose body is not JSON at all."""
        return cls("garbage", status=status, body=body)

    @classmethod
    def malformed(cls) -> Reply:
        """A 2xx JSON body without the fields the API promises (no choices / candidates)."""
        return cls("malformed")

    @classmethod
    def empty(cls) -> Reply:
        """A 2xx with the right shape but an empty choice/candidate list."""
        return cls("empty")

    @classmethod
    def hang(cls, seconds: float = HANG_S) -> Reply:
        """Never answer in time: sleeps `seconds` (far beyond any client timeout)."""
        return cls("hang", delay_s=seconds)


@dataclass
class RecordedRequest:
    """What a client actually sent."""

    method: str
    path: str
    headers: dict[str, str]
    body: Any  # parsed JSON, or None if the body was not JSON
    raw: bytes
    image_parts: int
    texts: list[str] = field(default_factory=list)
    model: str | None = None
    images: list[tuple[str, bytes]] = field(default_factory=list)  # (mime type, decoded bytes)


class StandinServer:
    """Base: runs a FastAPI app on uvicorn in a thread; subclasses define the API."""

    def __init__(self) -> None:
        self.requests: list[RecordedRequest] = []
        self.default: Reply = Reply.answer("ok")
        self.responder: Callable[[RecordedRequest], Reply] | None = None
        self.require_key: str | None = None
        self._script: deque[Reply] = deque()
        self._lock = threading.Lock()
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._ids = itertools.count(1)
        self._epoch = 0  # bumped by reset()/stop(): releases delays and hangs still pending
        self.port = 0

    # scripting -----------------------------------------------------------------------------
    def push(self, *replies: Reply) -> None:
        with self._lock:
            self._script.extend(replies)

    def reset(self) -> None:
        """Forget recorded requests and scripted behaviour (between tests)."""
        with self._lock:
            self._script.clear()
            self.requests.clear()
            self._epoch += 1
        self.default = Reply.answer("ok")
        self.responder = None
        self.require_key = None

    def _next_reply(self, request: RecordedRequest) -> Reply:
        with self._lock:
            self.requests.append(request)
            if self._script:
                return self._script.popleft()
        if self.responder is not None:
            return self.responder(request)
        return self.default

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    # serving -------------------------------------------------------------------------------
    def build_app(self) -> Any:
        raise NotImplementedError

    def start(self) -> StandinServer:
        import uvicorn

        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            self.build_app(),
            log_level="warning",
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=1,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [sock]}, daemon=True, name="standin"
        )
        self._thread.start()
        deadline = time.monotonic() + 10
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"{type(self).__name__} did not start on port {self.port}")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self._epoch += 1
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> StandinServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # shared request handling ---------------------------------------------------------------
    async def _handle(self, request: Any, parse: Callable[[Any], tuple[int, list[str]]]) -> Any:
        raw = await request.body()
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            body = None
        images: list[tuple[str, bytes]] = []
        texts: list[str] = []
        with contextlib.suppress(Exception):
            images, texts = parse(body)
        recorded = RecordedRequest(
            method=request.method,
            path=request.url.path,
            headers={k.lower(): v for k, v in request.headers.items()},
            body=body,
            raw=raw,
            image_parts=len(images),
            texts=texts,
            images=images,
            model=self._model_of(request, body),
        )
        if self.require_key is not None and self._key_of(recorded) != self.require_key:
            self._next_reply_record_only(recorded)
            return JSONResponse(self.error_body(401, "invalid API key", None), status_code=401)
        reply = self._next_reply(recorded)
        epoch = self._epoch
        deadline = time.monotonic() + reply.delay_s
        while self._epoch == epoch and (left := deadline - time.monotonic()) > 0:
            await asyncio.sleep(min(left, 0.05))
        if reply.kind == "hang":
            return Response(status_code=504)
        if reply.kind == "status":
            headers = dict(reply.headers)
            if reply.body is not None:
                return Response(
                    reply.body, status_code=reply.status, media_type="text/plain", headers=headers
                )
            body = self.error_body(reply.status, "scripted error", reply)
            return JSONResponse(body, reply.status, headers=headers)
        if reply.kind == "garbage":
            return Response(reply.body or "", status_code=reply.status, media_type="text/html")
        if reply.kind == "malformed":
            return JSONResponse({"unexpected": True, "id": next(self._ids)})
        if reply.kind == "empty":
            return JSONResponse(self.success_body("", recorded, empty=True))
        return JSONResponse(self.success_body(reply.text, recorded, reply=reply))

    def _next_reply_record_only(self, request: RecordedRequest) -> None:
        with self._lock:
            self.requests.append(request)

    def _model_of(self, request: Any, body: Any) -> str | None:
        return None

    def _key_of(self, request: RecordedRequest) -> str | None:
        raise NotImplementedError

    def error_body(self, status: int, message: str, reply: Reply | None) -> dict[str, Any]:
        raise NotImplementedError

    def success_body(
        self, text: str, request: RecordedRequest, empty: bool = False, reply: Reply | None = None
    ) -> dict:
        raise NotImplementedError


class OpenAIStandin(StandinServer):
    """Speaks `POST /v1/chat/completions` (and `GET /v1/models`); `base_url` ends in /v1."""

    @property
    def base_url(self) -> str:
        return f"{self.url}/v1"

    def build_app(self) -> Any:
        app = FastAPI(title="OpenAI chat-completions stand-in")

        @app.post("/v1/chat/completions")
        async def chat(request: Request) -> Any:
            return await self._handle(request, _openai_parts)

        @app.get("/v1/models")
        async def models() -> dict[str, Any]:
            return {"object": "list", "data": [{"id": "standin", "object": "model"}]}

        return app

    def _model_of(self, request: Any, body: Any) -> str | None:
        return body.get("model") if isinstance(body, dict) else None

    def _key_of(self, request: RecordedRequest) -> str | None:
        auth = request.headers.get("authorization", "")
        return auth[len("Bearer ") :] if auth.startswith("Bearer ") else None

    def error_body(self, status: int, message: str, reply: Reply | None) -> dict[str, Any]:
        code = reply.code if reply is not None and reply.code else status
        return {"error": {"message": message, "type": "standin_error", "code": code}}

    def success_body(
        self, text: str, request: RecordedRequest, empty: bool = False, reply: Reply | None = None
    ) -> dict:
        message: dict[str, Any] = {"role": "assistant", "content": text, "refusal": None}
        finish = "stop"
        if reply is not None and reply.kind == "refusal":
            message = {"role": "assistant", "content": None, "refusal": reply.text}
        elif reply is not None and reply.finish is not None:
            finish = reply.finish
            message["content"] = text or None
        choices = [] if empty else [{"index": 0, "message": message, "finish_reason": finish}]
        return {
            "id": f"chatcmpl-standin-{next(self._ids)}",
            "object": "chat.completion",
            "created": 0,
            "model": request.model or "standin",
            "choices": choices,
            "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
        }


class GeminiStandin(StandinServer):
    """Speaks `POST /v1beta/models/{model}:generateContent`; `base_url` is the server root."""

    @property
    def base_url(self) -> str:
        return self.url

    def build_app(self) -> Any:
        app = FastAPI(title="Gemini generateContent stand-in")

        @app.post("/v1beta/models/{model_method}")
        async def generate(model_method: str, request: Request) -> Any:
            if not model_method.endswith(":generateContent"):
                raise HTTPException(404, f"unknown method in {model_method!r}")
            return await self._handle(request, _gemini_parts)

        return app

    def _model_of(self, request: Any, body: Any) -> str | None:
        name = request.url.path.rsplit("/", 1)[-1]
        return name.split(":", 1)[0]

    def _key_of(self, request: RecordedRequest) -> str | None:
        return request.headers.get("x-goog-api-key")

    def error_body(self, status: int, message: str, reply: Reply | None) -> dict[str, Any]:
        error: dict[str, Any] = {"code": status, "message": message, "status": "STANDIN_ERROR"}
        if reply is not None and reply.retry_delay is not None:
            error["details"] = [
                {
                    "@type": "type.googleapis.com/google.rpc.RetryInfo",
                    "retryDelay": reply.retry_delay,
                }
            ]
        return {"error": error}

    def success_body(
        self, text: str, request: RecordedRequest, empty: bool = False, reply: Reply | None = None
    ) -> dict:
        candidate: dict[str, Any] = {
            "content": {"role": "model", "parts": [{"text": text}]},
            "finishReason": "STOP",
            "index": 0,
        }
        if reply is not None and reply.finish is not None:
            candidate["finishReason"] = reply.finish
            if not text:  # as the API sends it: a blocked answer has no content, a cut one
                if reply.finish == "MAX_TOKENS":  # only its role
                    candidate["content"] = {"role": "model"}
                else:
                    del candidate["content"]
        candidates = [] if empty else [candidate]
        return {
            "candidates": candidates,
            "usageMetadata": {"promptTokenCount": 1, "candidatesTokenCount": 1},
            "modelVersion": request.model or "standin",
        }


def _b64(data: str) -> bytes:
    try:
        return base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        return b""


def _openai_parts(body: Any) -> tuple[list[tuple[str, bytes]], list[str]]:
    images, texts = [], []
    for message in body.get("messages", []):
        content = message.get("content")
        if isinstance(content, str):
            texts.append(content)
            continue
        for part in content or []:
            if part.get("type") == "image_url":
                url = str((part.get("image_url") or {}).get("url", ""))
                head, _, data = url.partition(",")
                mime = (
                    head.removeprefix("data:").split(";", 1)[0] if head.startswith("data:") else ""
                )
                images.append((mime, _b64(data) if ";base64" in head else b""))
            elif part.get("type") == "text":
                texts.append(part.get("text", ""))
    return images, texts


def _gemini_parts(body: Any) -> tuple[list[tuple[str, bytes]], list[str]]:
    images, texts = [], []
    for content in body.get("contents", []):
        for part in content.get("parts", []):
            inline = part.get("inline_data") or part.get("inlineData")
            if inline is not None:
                mime = inline.get("mime_type") or inline.get("mimeType") or ""
                images.append((str(mime), _b64(str(inline.get("data", "")))))
            elif "text" in part:
                texts.append(part["text"])
    return images, texts
