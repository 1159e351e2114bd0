"""Strict parsing of model and teacher answers into exactly one strategy of S.

A model that says anything else is an error, never a guess: the controller only ever sees
a verified member of S (the paper's verifiable interface, eq. 9).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

from shared.messages import Strategy
from shared.vlm.text import answer_body

_NAMES = {s.value: s for s in Strategy}
_WORD = re.compile(r"^[\s\"'`*]*(?:strategy\s*[:=]\s*)?[\"'`*]*([a-z_]+)[\"'`*.!\s]*$", re.I)


class AnswerError(ValueError):
    """An answer that is not exactly one strategy of S."""

    def __init__(self, message: str, raw: str) -> None:
        super().__init__(message)
        self.raw = raw


@dataclass(frozen=True)
class ParsedAnswer:
    strategy: Strategy
    confidence: float | None = None
    rationale: str = ""


def _excerpt(raw: str, n: int = 120) -> str:
    return raw if len(raw) <= n else raw[:n] + "..."


def parse_strategy_text(raw: str) -> ParsedAnswer:
    """A bare strategy word (``"yield"``, ``"Strategy: yield."``) or a JSON object."""
    text = answer_body(raw)
    if text.startswith("{"):
        return parse_strategy_json(text)
    m = _WORD.match(text)
    if m is None or m.group(1).lower() not in _NAMES:
        raise AnswerError(f"answer is not one of {sorted(_NAMES)}: {_excerpt(raw)!r}", raw)
    return ParsedAnswer(_NAMES[m.group(1).lower()])


def parse_strategy_json(raw: str) -> ParsedAnswer:
    """``{"strategy": "<one of S>", "confidence": 0..1?, "rationale": str?}``, nothing looser."""
    text = answer_body(raw)  # some servers fence JSON even in JSON mode
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise AnswerError(f"answer is not JSON ({exc.msg}): {_excerpt(raw)!r}", raw) from exc
    if not isinstance(obj, dict):
        raise AnswerError(f"answer is JSON but not an object: {_excerpt(raw)!r}", raw)
    value = obj.get("strategy")
    if not isinstance(value, str) or value.strip().lower() not in _NAMES:
        raise AnswerError(f"answer's strategy {value!r} is not one of {sorted(_NAMES)}", raw)
    conf = obj.get("confidence")
    confidence: float | None = None
    if isinstance(conf, int | float) and not isinstance(conf, bool) and math.isfinite(conf):
        confidence = min(1.0, max(0.0, float(conf)))
    rationale = obj.get("rationale", "")
    return ParsedAnswer(
        _NAMES[value.strip().lower()],
        confidence,
        rationale[:500] if isinstance(rationale, str) else "",
    )
