"""Errors raised by the VLM layer. Messages say what failed and where, and never hold API keys."""

from __future__ import annotations


class VLMError(Exception):
    """Any failure of a VLM backend (local model or remote API)."""


class VLMTimeout(VLMError):  # noqa: N818 (public name fixed by the team)
    """The remote model did not answer in time, after all retries."""


class VLMConnectionError(VLMError):
    """The remote API could not be reached, after all retries."""


class VLMHTTPError(VLMError):
    """The remote API answered with a non-success HTTP status (`status`)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class VLMBadResponse(VLMError):  # noqa: N818 (public name fixed by the team)
    """The remote API answered 2xx but the body is not the shape its API promises."""


class VLMTruncated(VLMBadResponse):
    """The answer was cut off at the token limit (``finish_reason`` length, ``MAX_TOKENS``);
    ``text`` holds what came, which a caller whose format survives a cut may still use."""

    def __init__(self, message: str, text: str = "") -> None:
        super().__init__(message)
        self.text = text
