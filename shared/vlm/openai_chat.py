"""Client for any OpenAI-compatible chat-completions server (OpenAI, vLLM, SGLang, Ollama).

It is handed its `httpx.AsyncClient`, so tests aim it at a local stand-in speaking the same API.
"""

from __future__ import annotations

import base64
import re
from collections.abc import Sequence
from typing import Any

import httpx

from shared.vlm._http import RemoteClient, image_mime, merge_overrides
from shared.vlm.errors import VLMBadResponse

PROVIDER = "OpenAI-compatible server"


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
    ) -> None:
        super().__init__(base_url, model, api_key, http, timeout_s, retries, backoff_s)
        # merged last into every request body, e.g. {"max_completion_tokens": 256} for servers
        # that refuse `max_tokens`, or {"temperature": None} to drop a field (None removes it)
        self.extra_body = dict(extra_body or {})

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
            "max_tokens": int(max_tokens),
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
    ) -> str:
        """The text of the first choice. `images` are encoded image bytes (JPEG, or PNG/WebP),
        sent as `image_url` parts with base64 `data:` URLs."""
        headers = {"Content-Type": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        url = f"{self.base_url}/chat/completions"
        body = await self._post(
            url, headers, self.build_payload(prompt, images, system, json_schema, max_tokens)
        )
        return _first_choice_text(body, url)


def _first_choice_text(body: Any, url: str) -> str:
    try:
        content = body["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise VLMBadResponse(
            f"{PROVIDER} at {url} answered without choices[0].message.content"
        ) from None
    if isinstance(content, list):  # some servers return content parts
        texts = [p.get("text") for p in content if isinstance(p, dict)]
        if texts and all(isinstance(t, str) for t in texts):
            return "".join(texts)
    if not isinstance(content, str):
        raise VLMBadResponse(f"{PROVIDER} at {url} answered with non-text content")
    return content
