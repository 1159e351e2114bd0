"""Strict answer parsing: exactly one strategy of S, or an error."""

from __future__ import annotations

import pytest

from services.strategy.parsing import AnswerError, parse_strategy_json, parse_strategy_text
from shared.messages import Strategy


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        ("yield", Strategy.YIELD),
        ("  Stop.", Strategy.STOP),
        ('"overtake"', Strategy.OVERTAKE),
        ("Strategy: nudge", Strategy.NUDGE),
        ('{"strategy": "follow"}', Strategy.FOLLOW),
        ("<think>the child may run</think>\n\nstop", Strategy.STOP),  # a reasoning model
        ('```JSON\n{"strategy": "yield"}\n```', Strategy.YIELD),
        ("```yield```", Strategy.YIELD),
        ('```json {"strategy": "stop"}```', Strategy.STOP),
    ],
)
def test_text_answers_in_s(raw, expected):
    assert parse_strategy_text(raw).strategy is expected


@pytest.mark.parametrize(
    "raw",
    [
        "",
        "fly",
        "yield or stop",
        "I think we should yield",
        "cruise, follow",
        "{}",
        "stop <think>no</think>",  # thoughts only before the answer
        "<think>unfinished: stop",
    ],
)
def test_text_answers_outside_s_are_rejected(raw):
    with pytest.raises(AnswerError):
        parse_strategy_text(raw)


def test_json_answer_fields():
    p = parse_strategy_json('{"strategy": "Stop", "confidence": 1.7, "rationale": "ped"}')
    assert (p.strategy, p.confidence, p.rationale) == (Strategy.STOP, 1.0, "ped")
    p = parse_strategy_json('```json\n{"strategy": "cruise", "confidence": "high"}\n```')
    assert p.strategy is Strategy.CRUISE and p.confidence is None


@pytest.mark.parametrize(
    "raw", ["not json", "[1, 2]", '{"strategy": "teleport"}', '{"strategy": 3}', '{"s": "stop"}']
)
def test_json_answers_outside_s_are_rejected(raw):
    with pytest.raises(AnswerError):
        parse_strategy_json(raw)
