"""The strategy set S with what each template means (served by ``GET /v1/strategies``).

The numeric templates (theta = Gamma(s), path rule Psi) belong to the controller's template
file; these sentences describe their intent for people and for the strategy prompt.
"""

from __future__ import annotations

import logging
import tomllib
from pathlib import Path
from typing import Any

from shared.messages import STRATEGIES, Strategy

log = logging.getLogger("eamp.strategy")

MEANINGS: dict[Strategy, str] = {
    Strategy.CRUISE: "Nominal driving: track the route at the reference speed (theta_nom, P_nom).",
    Strategy.FOLLOW: "Cautious following: stay in lane behind the lead agent, reduced speed "
    "scale, larger safety margin.",
    Strategy.YIELD: "Yield: slow down strongly and let a crossing or merging agent pass first, "
    "then resume.",
    Strategy.NUDGE: "Nudge: keep the lane but shift laterally within it to pass a small or "
    "static obstacle with a safe margin.",
    Strategy.OVERTAKE: "Overtake: change to the free adjacent lane to pass a slow or stopped "
    "agent, then return.",
    Strategy.STOP: "Stop: brake to a standstill before the conflict point and hold.",
}

assert set(MEANINGS) == set(STRATEGIES), "every strategy needs a meaning"


def strategy_table(templates_path: Path | None) -> list[dict[str, Any]]:
    """One row per strategy: name, meaning and, if the controller's template file is readable,
    its ``description``, ``theta`` and ``path`` rule (read as data, never imported)."""
    templates: dict[str, Any] = {}
    if templates_path is not None:
        try:
            templates = tomllib.loads(templates_path.read_text())["strategies"]
        except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError) as exc:
            log.warning("strategy templates %s not used: %s", templates_path, exc)
    rows = []
    for s in STRATEGIES:
        row: dict[str, Any] = {"name": s.value, "meaning": MEANINGS[s]}
        t = templates.get(s.value)
        if isinstance(t, dict):
            row["template"] = {k: t[k] for k in ("description", "theta", "path") if k in t}
        rows.append(row)
    return rows
