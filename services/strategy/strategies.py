"""The strategy set S with what each template means (served by ``GET /v1/strategies``).

The numeric templates (theta = Gamma(s), path rule Psi) belong to the controller's template
file; these sentences describe their intent for people and for the strategy prompt.
"""

from __future__ import annotations

from shared.messages import STRATEGIES, Strategy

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


def strategy_names() -> list[str]:
    return [s.value for s in STRATEGIES]
