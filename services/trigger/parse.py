"""Strict parser of a VLM gate answer into (bit, description) (paper eq. 5).

Accepted answers (surrounding whitespace, a leading ``<think>`` block and one pair of code
fences are ignored, :func:`shared.vlm.text.answer_body`):

- ``0``                      -> (0, "")
- ``1: <description>``       -> (1, description); description non-empty, one line
- a JSON object ``{"anomaly": 0|1|true|false, "description": "..."}`` with exactly those
  keys (``description`` may be omitted or empty when anomaly is 0; required when 1).

Everything else is unparseable: :func:`parse_gate_answer` returns ``None`` and the caller
counts it as 0 and logs it. No fuzzy matching: "yes", "1 maybe", prose around the answer
are all rejected, so a prompt regression is visible instead of silently guessed.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from shared.vlm.text import answer_body

MAX_DESCRIPTION_CHARS = 200
_LINE = re.compile(r"^1\s*:\s*(?P<desc>[^\n]+)$")


@dataclass(frozen=True)
class GateAnswer:
    bit: bool
    description: str


def _clean_desc(desc: str) -> str | None:
    desc = desc.strip()
    if not desc or len(desc) > MAX_DESCRIPTION_CHARS or "\n" in desc:
        return None
    return desc


def parse_gate_answer(text: str) -> GateAnswer | None:
    """The (bit, description) in ``text``, or None when it does not follow the format."""
    if not isinstance(text, str):
        return None
    s = answer_body(text)
    if s == "0":
        return GateAnswer(False, "")
    line = _LINE.match(s)
    if line:
        desc = _clean_desc(line.group("desc"))
        return GateAnswer(True, desc) if desc else None
    if s.startswith("{"):
        return _parse_json(s)
    return None


def _parse_json(s: str) -> GateAnswer | None:
    try:
        obj = json.loads(s)
    except json.JSONDecodeError:
        return None
    if not isinstance(obj, dict) or "anomaly" not in obj:
        return None
    if set(obj) - {"anomaly", "description"}:
        return None
    flag = obj["anomaly"]
    if isinstance(flag, bool):
        bit = flag
    elif isinstance(flag, int) and flag in (0, 1):
        bit = bool(flag)
    else:
        return None
    desc = obj.get("description", "")
    if not isinstance(desc, str):
        return None
    if not bit:
        return GateAnswer(False, "")
    clean = _clean_desc(desc)
    return GateAnswer(True, clean) if clean else None


GATE_JSON_SCHEMA: dict[str, object] = {
    "type": "object",
    "properties": {
        "anomaly": {"type": "integer", "enum": [0, 1]},
        # no maxLength: OpenAI's strict mode refuses length keywords; the parser holds the
        # description to MAX_DESCRIPTION_CHARS
        "description": {"type": "string"},
    },
    "required": ["anomaly", "description"],
    "additionalProperties": False,
}
"""JSON schema offered to servers that support structured output (same strict format)."""
