"""Retry policy shared by the remote VLM clients: bounded attempts, exponential backoff on
timeouts, connection errors, 429 and 5xx; other statuses fail at once. Keys never reach logs."""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

import httpx

from shared.vlm.errors import (
    VLMBadResponse,
    VLMConnectionError,
    VLMHTTPError,
    VLMTimeout,
)

log = logging.getLogger("shared.vlm")

_BODY_EXCERPT_CHARS = 200
#: A numeric Retry-After from the server (on 429/5xx) is honoured, capped at this many seconds.
MAX_RETRY_AFTER_S = 10.0


def image_mime(data: bytes) -> str:
    """MIME type from the magic bytes (PNG, WebP, GIF); JPEG otherwise, as the project sends."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "image/png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    if data[:6] in (b"GIF87a", b"GIF89a"):
        return "image/gif"
    return "image/jpeg"


def redact(text: str, secret: str | None) -> str:
    """`text` with every occurrence of `secret` replaced (servers sometimes echo keys)."""
    if secret:
        text = text.replace(secret, "***")
    return text


def merge_overrides(target: dict[str, Any], overrides: dict[str, Any]) -> None:
    """Apply per-deployment request overrides in place; a ``None`` value removes the key."""
    for key, value in overrides.items():
        if value is None:
            target.pop(key, None)
        else:
            target[key] = value


class RemoteClient:
    """What the remote VLM clients share: endpoint, model, key, transport and retry policy.

    The ``httpx.AsyncClient`` is handed in (never opened here), so tests aim it at a local
    stand-in; the key is kept out of ``repr`` and of every error text.
    """

    provider = "remote VLM"

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None,
        http: httpx.AsyncClient,
        timeout_s: float,
        retries: int,
        backoff_s: float,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.model = model
        self._api_key = api_key or None
        self._http = http
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)

    def __repr__(self) -> str:
        key = "set" if self._api_key else "none"
        name = type(self).__name__
        return f"{name}(base_url={self.base_url!r}, model={self.model!r}, api_key={key})"

    async def _post(self, url: str, headers: dict[str, str], payload: dict[str, Any]) -> Any:
        return await post_json(
            self._http,
            url=url,
            headers=headers,
            payload=payload,
            timeout_s=self.timeout_s,
            retries=self.retries,
            backoff_s=self.backoff_s,
            provider=self.provider,
            secret=self._api_key,
        )


def _retryable_status(status: int) -> bool:
    return status == 429 or 500 <= status <= 599


async def post_json(
    http: httpx.AsyncClient,
    *,
    url: str,
    headers: dict[str, str],
    payload: dict[str, Any],
    timeout_s: float,
    retries: int,
    backoff_s: float,
    provider: str,
    secret: str | None,
) -> Any:
    """POST `payload` as JSON and return the decoded JSON body of the first 2xx answer.

    Raises VLMTimeout / VLMConnectionError / VLMHTTPError after 1 + `retries` attempts, or
    VLMHTTPError at once on a non-retryable status, or VLMBadResponse if the body is not JSON.
    """
    attempts = 1 + max(0, retries)
    last: Exception | None = None
    retry_after_s = 0.0
    for attempt in range(attempts):
        if attempt:
            delay_s = max(backoff_s * (2 ** (attempt - 1)), retry_after_s)
            log.info("%s retry %d/%d in %.2f s after %s", provider, attempt, retries, delay_s, last)
            await asyncio.sleep(delay_s)
            retry_after_s = 0.0
        try:
            response = await http.post(url, headers=headers, json=payload, timeout=timeout_s)
        except httpx.TimeoutException:
            last = VLMTimeout(
                f"{provider} at {url} did not answer within {timeout_s:g} s "
                f"(attempt {attempt + 1} of {attempts})"
            )
            continue
        except httpx.TransportError as exc:
            last = VLMConnectionError(
                f"{provider} at {url} unreachable: {type(exc).__name__}: "
                f"{redact(str(exc), secret)} (attempt {attempt + 1} of {attempts})"
            )
            continue
        status = response.status_code
        if 200 <= status <= 299:
            try:
                return response.json()
            except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
                excerpt = redact(response.text[:_BODY_EXCERPT_CHARS], secret)
                raise VLMBadResponse(
                    f"{provider} at {url} answered {status} with a body that is not JSON: "
                    f"{excerpt!r}"
                ) from None
        excerpt = redact(response.text[:_BODY_EXCERPT_CHARS], secret)
        error = VLMHTTPError(status, f"{provider} at {url} answered HTTP {status}: {excerpt!r}")
        if not _retryable_status(status):
            raise error
        retry_after_s = _retry_after_s(response)
        last = error
    assert last is not None
    raise last


def _retry_after_s(response: httpx.Response) -> float:
    """Seconds from a numeric Retry-After header, capped; 0 when absent or not a number."""
    try:
        value = float(response.headers.get("retry-after", "0"))
    except ValueError:
        return 0.0
    return min(max(value, 0.0), MAX_RETRY_AFTER_S)
