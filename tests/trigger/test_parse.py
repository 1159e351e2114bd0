"""The strict gate-answer parser on good and bad strings."""

from __future__ import annotations

import pytest

from services.trigger.parse import GateAnswer, parse_gate_answer


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("0", GateAnswer(False, "")),
        ("  0\n", GateAnswer(False, "")),
        (
            "1: pedestrian stepping onto the road",
            GateAnswer(True, "pedestrian stepping onto the road"),
        ),
        ("1:lead car brakes hard", GateAnswer(True, "lead car brakes hard")),
        ("```\n1: scooter cuts in\n```", GateAnswer(True, "scooter cuts in")),
        ('{"anomaly": 1, "description": "box on the road"}', GateAnswer(True, "box on the road")),
        ('{"anomaly": false, "description": ""}', GateAnswer(False, "")),
        ('{"anomaly": 0}', GateAnswer(False, "")),
        ('```json\n{"anomaly": true, "description": "x"}\n```', GateAnswer(True, "x")),
        ('```JSON\n{"anomaly": 0}\n```', GateAnswer(False, "")),
        ("```0```", GateAnswer(False, "")),  # one line: no language tag to take off
        ("```1: a car brakes```", GateAnswer(True, "a car brakes")),
        (
            "<think>\nthe car ahead...\n</think>\n\n1: lead car brakes",
            GateAnswer(True, "lead car brakes"),
        ),
    ],
)
def test_good_answers(text: str, expected: GateAnswer) -> None:
    assert parse_gate_answer(text) == expected


@pytest.mark.parametrize(
    "text",
    [
        "",
        "1",  # a positive needs a description
        "1:   ",
        "yes",
        "No anomaly.",
        "0 - nothing",
        "Answer: 1: jaywalker",
        "1: first line\nsecond line",
        "2: weird",
        "1: " + "x" * 300,
        '{"anomaly": 2, "description": "x"}',
        '{"anomaly": 1}',
        '{"anomaly": "1", "description": "x"}',
        '{"anomaly": 1, "description": "x", "extra": 1}',
        "{not json",
        "[1]",
        "ĠĠ<|im_end|>garbage",
    ],
)
def test_bad_answers_are_rejected(text: str) -> None:
    assert parse_gate_answer(text) is None
