"""Client for any OpenAI-compatible chat-completions server (OpenAI, vLLM, SGLang, Ollama).

It is handed its `httpx.AsyncClient`, so tests aim it at a local stand-in speaking the same API.
"""

from __future__ import annotations

import base64
import re
from collections.abc import Callable, Sequence
from typing import Any, Literal

import httpx

from shared.vlm._http import RemoteClient, image_mime, merge_overrides
from shared.vlm.errors import VLMBadResponse, VLMHTTPError, VLMTruncated

PROVIDER = "OpenAI-compatible server"
MaxTokensField = Literal["auto", "max_tokens", "max_completion_tokens"]


def max_tokens_field(base_url: str, choice: MaxTokensField = "auto") -> str:
    """The body field that limits the answer: OpenAI's own API refuses ``max_tokens`` for
    its reasoning models (gpt-5, o-series) and takes ``max_completion_tokens`` for all;
    local servers (vLLM, Ollama, SGLang) have long read ``max_tokens``."""
    if choice != "auto":
        return choice
    host = httpx.URL(base_url).host if base_url else ""
    return "max_completion_tokens" if host == "api.openai.com" else "max_tokens"


def image_data_url(image: bytes) -> str:
    """A base64 `data:` URL for encoded image bytes (JPEG; PNG/WebP/GIF are recognised)."""
    return f"data:{image_mime(image)};base64," + base64.b64encode(image).decode("ascii")


class OpenAIChatClient(RemoteClient):
    """`complete()` sends one user turn (images then text) and returns the assistant's text."""

    provider = PROVIDER

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None,
        http: httpx.AsyncClient,
        timeout_s: float = 30,
        retries: int = 2,
        backoff_s: float = 0.5,
        *,
        extra_body: dict[str, Any] | None = None,
        max_tokens_as: MaxTokensField = "auto",
    ) -> None:
        super().__init__(base_url, model, api_key, http, timeout_s, retries, backoff_s)
        # merged last into every request body, e.g. {"temperature": None} to drop a field for
        # a model that only takes its default (None removes it)
        self.extra_body = dict(extra_body or {})
        self.max_tokens_field = max_tokens_field(self.base_url, max_tokens_as)

    def build_payload(
        self,
        prompt: str,
        images: Sequence[bytes] = (),
        system: str | None = None,
        json_schema: dict | None = None,
        max_tokens: int = 256,
    ) -> dict[str, Any]:
        """The request body (no secrets in it)."""
        content: list[dict[str, Any]] = [
            {"type": "image_url", "image_url": {"url": image_data_url(img)}} for img in images
        ]
        content.append({"type": "text", "text": prompt})
        messages: list[dict[str, Any]] = []
        if system is not None:
            messages.append({"role": "system", "content": system})
        messages.append({"role": "user", "content": content})
        payload: dict[str, Any] = {
            "model": self.model,
            "messages": messages,
            self.max_tokens_field: int(max_tokens),
            "temperature": 0,
            "stream": False,
        }
        if json_schema is not None:
            name = re.sub(r"[^A-Za-z0-9_-]", "_", str(json_schema.get("title", "answer")))[:64]
            payload["response_format"] = {
                "type": "json_schema",
                "json_schema": {
                    "name": name or "answer",
                    "schema": json_schema,
                    # OpenAI's strict mode demands closed objects; only ask for it then
                    "strict": json_schema.get("additionalProperties") is False,
                },
            }
        merge_overrides(payload, self.extra_body)
        return payload

    async def complete(
        self,
        prompt: str,
        images: Sequence[bytes] = (),
        system: str | None = None,
        json_schema: dict | None = None,
        max_tokens: int = 256,
        on_failed_attempt: Callable[[Exception], None] | None = None,
    ) -> str:
        """The text of the first choice. `images` are encoded image bytes (JPEG, or PNG/WebP),
        sent as `image_url` parts with base64 `data:` URLs. `on_failed_attempt` is told of
        each attempt that failed and was retried (what a caller's own deadline would hide)."""
        headers = {"Content-Type": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        url = f"{self.base_url}/chat/completions"
        try:
            body = await self._post(
                url,
                headers,
                self.build_payload(prompt, images, system, json_schema, max_tokens),
                on_failed_attempt,
            )
        except VLMHTTPError as exc:
            if exc.status == 404 and (hint := missing_v1_hint(self.base_url)):
                raise VLMHTTPError(404, f"{exc}; {hint}") from None
            raise
        return _first_choice_text(body, url)


def missing_v1_hint(base_url: str) -> str | None:
    """Why a 404 may be the base URL's fault: OpenAI-compatible servers (vLLM, llama.cpp,
    Ollama, LM Studio, OpenAI itself) serve ``/v1/chat/completions``, and a base URL given
    without its ``/v1`` reaches ``/chat/completions``, which they do not serve."""
    path = httpx.URL(base_url).path.rstrip("/")
    if any(re.fullmatch(r"v\d+[a-z0-9]*", part) for part in path.split("/")):  # v1, v1beta
        return None  # a version in the path: the server's own layout
    base = base_url.rstrip("/")
    return f"the base URL has no /v1: most OpenAI-compatible servers answer at {base}/v1"


def _first_choice_text(body: Any, url: str) -> str:
    """choices[0]'s text; a refusal, a filtered answer or one cut at the token limit is an
    error that says so (VLMTruncated keeps the text that came)."""
    try:
        choice = body["choices"][0]
        message = choice["message"]
        content = message.get("content")
    except (KeyError, IndexError, TypeError, AttributeError):
        raise VLMBadResponse(
            f"{PROVIDER} at {url} answered without choices[0].message.content"
        ) from None
    finish = choice.get("finish_reason") if isinstance(choice, dict) else None
    refusal = message.get("refusal")
    if content is None and isinstance(refusal, str) and refusal:
        raise VLMBadResponse(f"{PROVIDER} at {url} refused to answer: {refusal[:200]!r}")
    if finish == "content_filter":
        raise VLMBadResponse(
            f"{PROVIDER} at {url} withheld the answer (finish_reason content_filter)"
        )
    if isinstance(content, list):  # some servers return content parts
        texts = [p.get("text") for p in content if isinstance(p, dict)]
        if texts and all(isinstance(t, str) for t in texts):
            content = "".join(texts)
    if content is None and finish == "length":
        content = ""
    if not isinstance(content, str):
        why = f" (finish_reason {finish})" if finish else ""
        raise VLMBadResponse(f"{PROVIDER} at {url} answered with non-text content{why}")
    if finish == "length":
        raise VLMTruncated(
            f"{PROVIDER} at {url} cut the answer off at the token limit (finish_reason "
            f"length) after {len(content)} characters: raise the limit",
            content,
        )
    return content
