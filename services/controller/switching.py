"""Sustained activation sigma_t and the hybrid update law (paper eq. 12). Pure, no I/O.

Inputs arrive as trigger events (the filtered bit tau*_t) and strategy decisions, each taking
effect at ``sim_time_s + latency_ms / 1000``. :meth:`SustainedActivation.update` replays
everything effective up to ``t`` in time order and answers which strategy is in force:

- sigma_t = 1 while the filtered trigger is on, or within ``hold_s`` after it went off;
- a decision becomes the active strategy once effective, and (re)starts the hold, so a
  decision that arrives after a short trigger still runs for the minimum hold time;
- while a decision is pending (inference latency) the previous configuration stays in force;
- sigma_t = 0 returns to the nominal configuration (strategy ``None``).
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass

from shared.messages import Strategy, StrategyDecision, TriggerEvent


@dataclass(frozen=True)
class Activation:
    """The switching state at one instant."""

    t_s: float
    sigma: bool
    strategy: Strategy | None  # None: nominal configuration (theta_nom, P_nom)
    trigger_on: bool
    hold_until_s: float
    pending: int  # inputs received but not yet effective


class SustainedActivation:
    """sigma_t with a minimum hold time; feed it events, ask it at each tick."""

    def __init__(self, hold_s: float = 3.0) -> None:
        if hold_s < 0:
            raise ValueError(f"hold_s must be >= 0, got {hold_s}")
        self.hold_s = hold_s
        self.reset()

    def reset(self) -> None:
        self._queue: list[tuple[float, int, str, float, object]] = []
        self._seq = itertools.count()
        # per kind, the input time of the newest input applied: an older one that takes
        # effect later (its answer took longer) is superseded, not applied over it
        self._newest: dict[str, float] = {}
        self.trigger_on = False
        self.hold_until_s = float("-inf")
        self.strategy: Strategy | None = None
        self.t_s = float("-inf")

    # --- inputs ------------------------------------------------------------------------
    def add_trigger(self, effective_s: float, filtered: bool, input_s: float | None = None) -> None:
        """``input_s``: the time of the data it was computed from (default: ``effective_s``)."""
        src = effective_s if input_s is None else input_s
        heapq.heappush(self._queue, (effective_s, next(self._seq), "trigger", src, bool(filtered)))

    def add_decision(
        self, effective_s: float, strategy: Strategy, input_s: float | None = None
    ) -> None:
        src = effective_s if input_s is None else input_s
        value = Strategy(strategy)
        heapq.heappush(self._queue, (effective_s, next(self._seq), "decision", src, value))

    def on_trigger(self, event: TriggerEvent) -> None:
        eff = event.sim_time_s + event.latency_ms / 1000.0
        self.add_trigger(eff, event.filtered, event.sim_time_s)

    def on_decision(self, decision: StrategyDecision) -> None:
        eff = decision.sim_time_s + decision.latency_ms / 1000.0
        self.add_decision(eff, decision.strategy, decision.sim_time_s)

    # --- state -------------------------------------------------------------------------
    def _sigma(self, t_s: float) -> bool:
        return self.trigger_on or t_s < self.hold_until_s

    def _expire(self, t_s: float) -> None:
        if not self._sigma(t_s):
            self.strategy = None

    def update(self, t_s: float) -> Activation:
        """Apply every input effective at or before ``t_s`` and return the state at ``t_s``."""
        while self._queue and self._queue[0][0] <= t_s:
            eff, _, kind, src, value = heapq.heappop(self._queue)
            if src < self._newest.get(kind, float("-inf")):
                continue  # superseded by a newer input of its kind, already in force
            self._newest[kind] = src
            self._expire(eff)
            if kind == "trigger":
                if value:
                    self.trigger_on = True
                elif self.trigger_on:
                    self.trigger_on = False
                    self.hold_until_s = max(self.hold_until_s, eff + self.hold_s)
            else:
                assert isinstance(value, Strategy)
                self.strategy = value
                self.hold_until_s = max(self.hold_until_s, eff + self.hold_s)
        self._expire(t_s)
        self.t_s = t_s
        return Activation(
            t_s=t_s,
            sigma=self._sigma(t_s),
            strategy=self.strategy,
            trigger_on=self.trigger_on,
            hold_until_s=self.hold_until_s,
            pending=len(self._queue),
        )
