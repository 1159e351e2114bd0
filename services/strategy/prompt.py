"""The editable strategy prompt P_strategy (prompts/strategy.txt), rendered per request.

Placeholders: ``{speed_mps}``, ``{accel_mps2}``, ``{steer_rad}`` (format specs allowed),
``{description}`` (the trigger's anomaly text) and ``{answer_format}`` (what shape of answer
the backend parses). The file is validated when loaded, so a typo fails at start-up.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from pathlib import Path

from shared.messages import EgoState

WORD_ANSWER = (
    "Answer with exactly one word, the strategy name: cruise, follow, yield, nudge, overtake "
    "or stop."
)
JSON_ANSWER = (
    'Answer with one JSON object: {"strategy": one of "cruise", "follow", "yield", "nudge", '
    '"overtake", "stop"; "confidence": a number from 0 to 1; "rationale": one short sentence}.'
)
FIELDS = {"speed_mps", "accel_mps2", "steer_rad", "description", "answer_format"}


class PromptError(ValueError):
    """A prompt file that is missing or uses an unknown placeholder."""


@dataclass(frozen=True)
class StrategyPrompt:
    template: str
    path: Path | None = None

    @classmethod
    def load(cls, path: str | Path) -> StrategyPrompt:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise PromptError(f"strategy prompt {path}: cannot read ({exc})") from exc
        prompt = cls(text, path)
        prompt.check()
        return prompt

    def check(self) -> None:
        where = self.path or "<prompt>"
        try:
            names = {f for _, f, _, _ in string.Formatter().parse(self.template) if f is not None}
        except ValueError as exc:
            raise PromptError(f"strategy prompt {where}: bad placeholder syntax ({exc})") from exc
        unknown = names - FIELDS
        if unknown:
            raise PromptError(
                f"strategy prompt {where}: unknown placeholder(s) {sorted(unknown)}; "
                f"known: {sorted(FIELDS)}"
            )
        self.render(EgoState(sim_time_s=0, tick=0, x_m=0, y_m=0, yaw_rad=0, speed_mps=0), "", "")

    def render(self, ego: EgoState, description: str, answer_format: str) -> str:
        try:
            return self.template.format(
                speed_mps=ego.speed_mps,
                accel_mps2=ego.accel_mps2,
                steer_rad=ego.steer_rad,
                description=description.strip() or "(none given)",
                answer_format=answer_format,
            )
        except (ValueError, KeyError, IndexError) as exc:
            raise PromptError(f"strategy prompt {self.path or '<prompt>'}: {exc}") from exc
