"""The gate backend interface: a clip in, (bit, description) out (paper eq. 5)."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass
from typing import ClassVar

from services.trigger.clip import Clip
from services.trigger.parse import parse_gate_answer

log = logging.getLogger("eamp.trigger.gate")

#: the error of an answer that came but was not in the format: the model's doing, so the
#: episode is still the method's (every other error means the gate did not answer)
UNPARSEABLE = "unparseable"


@dataclass(frozen=True)
class GateResult:
    """One gate answer. ``ok`` is False when the answer was unusable and counted as 0."""

    bit: bool
    description: str = ""
    ok: bool = True
    error: str = ""


class GateBackend(ABC):
    """A semantic gate F_gate. Implementations keep blocking work off the event loop."""

    name: ClassVar[str] = ""

    def __init__(self) -> None:
        self.stats: Counter[str] = Counter()

    @abstractmethod
    async def evaluate(self, clip: Clip) -> GateResult:
        """Judge one clip; never raises for a bad model answer (that is raw 0, counted)."""

    async def aclose(self) -> None:  # noqa: B027 (optional hook)
        """Release clients and models."""

    def _unusable(self, reason: str, detail: str) -> GateResult:
        self.stats[reason] += 1
        log.warning(
            "gate %s: %s (counted as 0; %d so far): %.200s",
            self.name,
            reason,
            self.stats[reason],
            detail,
        )
        return GateResult(False, "", ok=False, error=reason)

    def _from_answer(self, answer: str) -> GateResult:
        """A VLM gate's text answer, parsed strictly; unparseable is unusable (counted as 0)."""
        self.last_answer = answer
        self.stats["answers"] += 1
        parsed = parse_gate_answer(answer)
        if parsed is None:
            return self._unusable(UNPARSEABLE, repr(answer))
        return GateResult(parsed.bit, parsed.description)
