"""What a trigger description says, read without a model (pure; no torch).

The compact gate writes ``"hard_brake (p=0.93)"``, dataset keyframes ``"jaywalk: pedestrian
..."``; PCS and OCP name no kind. The student's state input and the edge tracker's "a new kind
of anomaly" rule both read the kind from here, so they cannot disagree.
"""

from __future__ import annotations

import re

from shared.messages import EventKind

EVENT_KINDS: tuple[str, ...] = tuple(k.value for k in EventKind)
_NEGATED = re.compile(r"\b(?:no|not|without)\s+(?:(?:an?|any)\s+)?$")


def event_kind_of(description: str) -> str | None:
    """The event kind a description starts with, else the first kind named anywhere in it
    that is not negated ("no cut_in ahead" names none), else None."""
    text = description.strip().lower()
    for kind in EVENT_KINDS:
        if text.startswith(kind):
            return kind
    named = []
    for kind in EVENT_KINDS:
        for m in re.finditer(re.escape(kind), text):
            if not _NEGATED.search(text[: m.start()]):
                named.append((m.start(), kind))
                break
    return min(named)[1] if named else None
