"""``teacher``: proxy to a cloud VLM (Gemini generateContent or any OpenAI-compatible server).

The answer must be JSON whose ``strategy`` is one of S (the schema says so too); anything else
is rejected as a BackendError so the service's fallback policy decides. The API key lives
only inside the shared.vlm client; it is never logged or echoed.
"""

from __future__ import annotations

import asyncio
import logging

from services.strategy.backends import register
from services.strategy.backends.base import (
    Backend,
    BackendAnswer,
    BackendError,
    BackendNotLoadedError,
    StrategyInput,
)
from services.strategy.parsing import AnswerError, parse_strategy_json
from services.strategy.prompt import JSON_ANSWER, PromptError, StrategyPrompt
from shared.jpeg import encode_jpeg
from shared.messages import STRATEGIES

log = logging.getLogger("eamp.strategy.teacher")

SYSTEM = "You are a careful driving-strategy expert. Answer only in the requested JSON format."


def answer_schema(provider: str) -> dict:
    """JSON schema of the answer; ``strategy`` is an enum of S."""
    props = {
        "strategy": {"type": "string", "enum": [s.value for s in STRATEGIES]},
        "confidence": {"type": "number"},
        "rationale": {"type": "string"},
    }
    if provider == "gemini":
        return {
            "type": "object",
            "properties": props,
            "required": ["strategy", "confidence", "rationale"],
            "propertyOrdering": ["strategy", "confidence", "rationale"],
        }
    return {
        "title": "strategy_decision",
        "type": "object",
        "properties": props,
        "required": ["strategy", "confidence", "rationale"],
        "additionalProperties": False,
    }


def _jpeg(data: bytes, mime: str, image) -> bytes:
    """The teacher clients send image/jpeg: re-encode PNG input."""
    if mime == "image/jpeg":
        return data
    return encode_jpeg(image, 92)


@register
class TeacherBackend(Backend):
    name = "teacher"
    kind = "teacher"
    description = "cloud teacher proxy: Gemini generateContent or an OpenAI-compatible server"

    async def load(self) -> None:
        t = self.ctx.settings.teacher
        if self.ctx.http is None:
            raise BackendNotLoadedError(
                "teacher backend needs an HTTP client (service not started)"
            )
        if not t.model:
            raise BackendNotLoadedError("teacher needs a model: set EAMP_STRATEGY_TEACHER__MODEL")
        try:
            self.prompt = StrategyPrompt.load(self.ctx.settings.prompt_path)
        except PromptError as exc:
            raise BackendNotLoadedError(str(exc)) from exc
        key = t.api_key.get_secret_value() or None
        if key is None and not t.base_url:  # a local server may not need one; these do
            raise BackendNotLoadedError(
                f"teacher: {t.provider}'s public endpoint ({t.resolved_base_url()}) needs a key: "
                "set EAMP_STRATEGY_TEACHER__API_KEY, or EAMP_STRATEGY_TEACHER__BASE_URL for "
                "a local OpenAI-compatible server"
            )
        common = dict(
            model=t.model,
            api_key=key,
            http=self.ctx.http,
            timeout_s=t.timeout_s,
            retries=t.retries,
            backoff_s=t.backoff_s,
        )
        if t.provider == "gemini":
            from shared.vlm.gemini import GeminiClient

            self.client = GeminiClient(
                t.resolved_base_url(), **common, extra_generation_config=t.extra_generation_config
            )
        else:
            from shared.vlm.openai_chat import OpenAIChatClient

            self.client = OpenAIChatClient(
                t.resolved_base_url(),
                **common,
                extra_body=t.extra_body,
                max_tokens_as=t.max_tokens_as,
            )
        self.provider = t.provider
        self.schema = answer_schema(t.provider)
        self.model_name = f"{t.provider}:{t.model}"

    async def decide(self, inp: StrategyInput) -> BackendAnswer:
        from shared.vlm.errors import VLMError

        text = self.prompt.render(inp.ego, inp.description, JSON_ANSWER)
        frames = list(inp.clip) or [inp.image]
        images = [_jpeg(f.data, f.mime, f.image) for f in frames]
        t = self.ctx.settings.teacher
        failed: list[str] = []  # this call's failed attempts (calls may overlap)

        def note(exc: Exception) -> None:
            failed.append(str(exc))

        if self.provider == "gemini":
            call = self.client.generate(
                text, images, system=SYSTEM, response_schema=self.schema, on_failed_attempt=note
            )
        else:
            call = self.client.complete(
                text,
                images,
                system=SYSTEM,
                json_schema=self.schema,
                max_tokens=t.max_tokens,
                on_failed_attempt=note,
            )
        try:
            raw = await asyncio.wait_for(call, t.deadline_s)
        except TimeoutError:
            last = failed[-1] if failed else None
            raise BackendError(
                f"teacher {self.model_name} gave no answer within its deadline of "
                f"{t.deadline_s:g} s (EAMP_STRATEGY_TEACHER__DEADLINE_S; {1 + t.retries} "
                f"attempt(s) of up to {t.timeout_s:g} s each)"
                + (f"; the last failed attempt: {last}" if last else "")
            ) from None
        except VLMError as exc:
            raise BackendError(f"teacher {self.model_name} failed: {exc}") from exc
        try:
            parsed = parse_strategy_json(raw)
        except AnswerError as exc:
            log.warning("teacher answer rejected: %s", exc)
            raise BackendError(f"teacher {self.model_name} answer rejected: {exc}") from exc
        return BackendAnswer(
            strategy=parsed.strategy,
            confidence=1.0 if parsed.confidence is None else parsed.confidence,
            rationale=parsed.rationale,
            model=self.model_name,
        )
