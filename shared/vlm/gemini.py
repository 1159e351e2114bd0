"""Client for the Gemini API `generateContent` method (REST, v1beta), API key in a header.

Handed its `httpx.AsyncClient`, so tests aim it at a local stand-in speaking the same API.
"""

from __future__ import annotations

import base64
from collections.abc import Callable, Sequence
from typing import Any

import httpx

from shared.vlm._http import RemoteClient, image_mime, merge_overrides
from shared.vlm.errors import VLMBadResponse, VLMTruncated

PROVIDER = "Gemini API"
GEMINI_BASE_URL = "https://generativelanguage.googleapis.com"


class GeminiClient(RemoteClient):
    """`generate()` sends one user turn (images, then text); returns the first candidate text."""

    provider = PROVIDER

    def __init__(
        self,
        base_url: str = GEMINI_BASE_URL,
        *,
        model: str,
        api_key: str | None,
        http: httpx.AsyncClient,
        timeout_s: float = 30,
        retries: int = 2,
        backoff_s: float = 0.5,
        extra_generation_config: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(base_url, model, api_key, http, timeout_s, retries, backoff_s)
        # merged into generationConfig, e.g. {"maxOutputTokens": 256}; None removes a field
        self.extra_generation_config = dict(extra_generation_config or {})

    def build_payload(
        self,
        prompt: str,
        images: Sequence[bytes] = (),
        system: str | None = None,
        response_schema: dict | None = None,
    ) -> dict[str, Any]:
        """The request body (no secrets in it)."""
        parts: list[dict[str, Any]] = [
            {
                "inline_data": {
                    "mime_type": image_mime(img),
                    "data": base64.b64encode(img).decode("ascii"),
                }
            }
            for img in images
        ]
        parts.append({"text": prompt})
        payload: dict[str, Any] = {"contents": [{"role": "user", "parts": parts}]}
        if system is not None:
            payload["system_instruction"] = {"parts": [{"text": system}]}
        # Gemini 3 models are tuned for their default temperature (1.0), and Google advises
        # against lowering it (looping, degraded answers); older ones answer steadier at 0
        config: dict[str, Any] = {} if self.model.startswith("gemini-3") else {"temperature": 0}
        if response_schema is not None:
            config["responseMimeType"] = "application/json"
            config["responseSchema"] = response_schema
        merge_overrides(config, self.extra_generation_config)
        payload["generationConfig"] = config
        return payload

    async def generate(
        self,
        prompt: str,
        images: Sequence[bytes] = (),
        system: str | None = None,
        response_schema: dict | None = None,
        on_failed_attempt: Callable[[Exception], None] | None = None,
    ) -> str:
        """Text of candidates[0] (its text parts joined). `images` are encoded image bytes
        (JPEG, or PNG/WebP), sent as `inline_data` parts. `on_failed_attempt`: as for
        :meth:`OpenAIChatClient.complete`."""
        headers = {"Content-Type": "application/json"}
        if self._api_key:
            headers["x-goog-api-key"] = self._api_key
        url = f"{self.base_url}/v1beta/models/{self.model}:generateContent"
        body = await self._post(
            url,
            headers,
            self.build_payload(prompt, images, system, response_schema),
            on_failed_attempt,
        )
        return _first_candidate_text(body, url)


def _first_candidate_text(body: Any, url: str) -> str:
    """candidates[0]'s text parts joined (thought summaries left out); a blocked, filtered
    or token-limited answer is an error that names its finish reason (VLMTruncated keeps
    the text that came)."""
    if not isinstance(body, dict):
        raise VLMBadResponse(f"{PROVIDER} at {url} answered with a non-object JSON body")
    candidates = body.get("candidates")
    if not candidates:
        reason = (body.get("promptFeedback") or {}).get("blockReason")
        why = f" (prompt blocked: {reason})" if reason else ""
        raise VLMBadResponse(f"{PROVIDER} at {url} answered without candidates{why}")
    first = candidates[0] if isinstance(candidates, list) else None
    finish = first.get("finishReason") if isinstance(first, dict) else None
    try:
        parts = first.get("content", {}).get("parts", []) if finish else first["content"]["parts"]
        texts = [
            p["text"] for p in parts if isinstance(p, dict) and "text" in p and not p.get("thought")
        ]
    except (KeyError, IndexError, TypeError, AttributeError):
        raise VLMBadResponse(
            f"{PROVIDER} at {url} answered without candidates[0].content.parts"
        ) from None
    if not all(isinstance(t, str) for t in texts):
        raise VLMBadResponse(f"{PROVIDER} at {url} answered with non-text parts")
    text = "".join(texts)
    if finish == "MAX_TOKENS":
        hint = "" if text else " before any text (a thinking model may have spent the budget)"
        raise VLMTruncated(
            f"{PROVIDER} at {url} cut the answer off at the token limit (finish MAX_TOKENS)"
            f"{hint}: raise maxOutputTokens",
            text,
        )
    if finish not in (None, "STOP", "FINISH_REASON_UNSPECIFIED"):
        raise VLMBadResponse(f"{PROVIDER} at {url} withheld the answer (finish {finish})")
    if not texts:
        raise VLMBadResponse(f"{PROVIDER} at {url} answered with no text (finish {finish})")
    return text
