"""Retry policy shared by the remote VLM clients: bounded attempts, exponential backoff on
timeouts, connection errors, 429 and 5xx; other statuses fail at once. Keys never reach logs."""

from __future__ import annotations

import asyncio
import contextlib
import email.utils
import json
import logging
from collections.abc import Callable
from datetime import UTC, datetime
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
#: The wait a server asks for (on 429/5xx) is honoured up to this many seconds; a longer one
#: (a quota that resets in a minute) fails at once instead of spending the attempts.
MAX_RETRY_AFTER_S = 10.0
#: Error codes a retry cannot cure (OpenAI's: the account has no credit left).
FINAL_ERROR_CODES = frozenset({"insufficient_quota"})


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
    """`text` with every occurrence of `secret` replaced (servers sometimes echo keys), also
    as a repr would escape it; cut a text to length after this, never before."""
    if secret:
        text = text.replace(secret, "***")
        escaped = repr(secret)[1:-1]
        if escaped != secret:
            text = text.replace(escaped, "***")
    return text


def redact_json(obj: Any, secret: str | None) -> Any:
    """A decoded JSON body with :func:`redact` applied to every string in it: an answer, a
    refusal or a rationale that echoes the key never leaves the client."""
    if not secret:
        return obj
    if isinstance(obj, str):
        return redact(obj, secret)
    if isinstance(obj, list):
        return [redact_json(v, secret) for v in obj]
    if isinstance(obj, dict):
        return {redact(k, secret): redact_json(v, secret) for k, v in obj.items()}
    return obj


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

    async def _post(
        self,
        url: str,
        headers: dict[str, str],
        payload: dict[str, Any],
        on_failed_attempt: Callable[[Exception], None] | None = None,
    ) -> Any:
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
            on_failed_attempt=on_failed_attempt,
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
    on_failed_attempt: Callable[[Exception], None] | None = None,
) -> Any:
    """POST `payload` as JSON and return the decoded JSON body of the first 2xx answer.

    Raises VLMTimeout / VLMConnectionError / VLMHTTPError after 1 + `retries` attempts, or
    VLMHTTPError at once on a non-retryable status, or VLMBadResponse if the body is not JSON.
    """
    attempts = 1 + max(0, retries)
    last: Exception | None = None
    retry_after_s = 0.0
    for attempt in range(attempts):
        if last is not None and on_failed_attempt is not None:
            on_failed_attempt(last)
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
                return redact_json(response.json(), secret)
            except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
                excerpt = redact(response.text, secret)[:_BODY_EXCERPT_CHARS]
                raise VLMBadResponse(
                    f"{provider} at {url} answered {status} with a body that is not JSON: "
                    f"{excerpt!r}"
                ) from None
        excerpt = redact(response.text, secret)[:_BODY_EXCERPT_CHARS]
        error = VLMHTTPError(status, f"{provider} at {url} answered HTTP {status}: {excerpt!r}")
        if not _retryable_status(status):
            raise error
        if _error_code(response) in FINAL_ERROR_CODES:
            raise VLMHTTPError(status, f"{error} (not retried: it would fail the same way)")
        wanted_s = _retry_after_s(response)
        if wanted_s > MAX_RETRY_AFTER_S and attempt + 1 < attempts:
            raise VLMHTTPError(
                status,
                f"{error} (the server asks to wait {wanted_s:g} s before another attempt, "
                f"more than the {MAX_RETRY_AFTER_S:g} s a retry waits: not retried)",
            )
        retry_after_s = wanted_s
        last = error
    assert last is not None
    raise last


def _retry_after_s(response: httpx.Response) -> float:
    """Seconds the server asks to wait before the next attempt, 0 when it does not say:
    ``retry-after-ms``, ``Retry-After`` (seconds or an HTTP date), or Gemini's
    ``google.rpc.RetryInfo`` detail in the error body (``"retryDelay": "58s"``)."""
    headers = response.headers
    with contextlib.suppress(ValueError):
        if "retry-after-ms" in headers:
            return max(float(headers["retry-after-ms"]) / 1000.0, 0.0)
    value = headers.get("retry-after")
    if value is not None:
        with contextlib.suppress(ValueError):
            return max(float(value), 0.0)
        with contextlib.suppress(TypeError, ValueError, IndexError, OverflowError):
            when = email.utils.parsedate_to_datetime(value)
            return max((when - datetime.now(UTC)).total_seconds(), 0.0)
    for detail in _error_field(response, "details") or []:
        if isinstance(detail, dict) and str(detail.get("@type", "")).endswith("RetryInfo"):
            delay = str(detail.get("retryDelay", ""))
            with contextlib.suppress(ValueError):
                return max(float(delay.removesuffix("s")), 0.0)
    return 0.0


def _error_field(response: httpx.Response, name: str) -> Any:
    """``error.<name>`` of a JSON error body (OpenAI's and Gemini's shape), else None."""
    try:
        body = response.json()
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
        return None
    error = body.get("error") if isinstance(body, dict) else None
    return error.get(name) if isinstance(error, dict) else None


def _error_code(response: httpx.Response) -> Any:
    return _error_field(response, "code")
