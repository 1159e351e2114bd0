"""When the strategy service is asked: edges of the filtered trigger bit (pure; the node feeds it).

An edge is an evaluation that needs a (new) strategy decision:

- ``rise``: the first evaluation whose ``filtered`` bit is 1 after one that was 0 (the paper's
  trigger event);
- ``kind``: while the bit stays 1, the description names an event kind not yet asked about
  since the bit rose (the anomaly changed: cargo first, then the lead brakes; a jaywalk, then
  a cut-in); a gate flickering between two kinds asks once for each, and descriptions that
  name no kind (PCS, OCP) never make one;
- ``refresh``: while the bit stays 1, ``requery_s`` of sim time passed since the last edge. A
  persistent anomaly (a static obstacle, slow traffic) otherwise keeps the first answer for
  good, although the scene it was given for has moved on.

An edge becomes *due* at its effective time (event sim time + trigger latency) and is handed out
exactly once. Everything is keyed on sim time and evaluation order, so lockstep stays
deterministic.

A trigger process that restarts mid-episode numbers its evaluations from 0 again: an
``eval_id`` that goes back with a *later* sim time is that (counted in ``restarts``, and the
filtered bit starts low again, as the new process's filter does), not a late evaluation.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

from services.strategy.descriptions import event_kind_of
from shared.messages import TriggerEvent

EPS_S = 1e-9
EdgeReason = Literal["rise", "kind", "refresh"]


@dataclass(frozen=True)
class Edge:
    eval_id: int
    event_time_s: float
    effective_s: float
    description: str
    reason: EdgeReason = "rise"


@dataclass
class EdgeTracker:
    """Feed events in any order per batch; they are applied in sim time order (``eval_id``
    order for one trigger process).

    ``requery_s``: 0 turns the refresh rule off; ``on_kind_change`` the kind rule.
    """

    requery_s: float = 0.0
    on_kind_change: bool = False
    filtered: bool = False
    last_eval_id: int = -1
    pending: list[Edge] = field(default_factory=list)
    edges_seen: int = 0
    stale: int = 0
    restarts: int = 0  # the trigger began counting again (a new process, same episode)
    last_event_s: float = float("-inf")  # sim time of the last applied evaluation
    _asked_s: float = float("-inf")
    _asked_kinds: set[str] = field(default_factory=set)  # since the bit last rose

    def __post_init__(self) -> None:
        if self.requery_s < 0:
            raise ValueError(f"requery_s must be >= 0, got {self.requery_s}")

    def _reason(self, ev: TriggerEvent, kind: str | None) -> EdgeReason | None:
        if not ev.filtered:
            return None
        if not self.filtered:
            self._asked_kinds.clear()
            return "rise"
        if self.on_kind_change and kind is not None and kind not in self._asked_kinds:
            return "kind"
        if self.requery_s and ev.sim_time_s - self._asked_s >= self.requery_s - EPS_S:
            return "refresh"
        return None

    def observe(self, events: Iterable[TriggerEvent]) -> list[Edge]:
        """Apply new events; return the edges they contain (also queued as pending)."""
        new = []
        for ev in sorted(events, key=lambda e: (e.sim_time_s, e.eval_id)):
            if ev.sim_time_s < self.last_event_s - EPS_S or (
                ev.eval_id <= self.last_eval_id and ev.sim_time_s <= self.last_event_s + EPS_S
            ):
                self.stale += 1  # a late or repeated evaluation cannot change the past
                continue
            if ev.eval_id <= self.last_eval_id:  # numbered from 0 again, later: a restart
                self.restarts += 1
                self.filtered = False
                self._asked_kinds.clear()
            self.last_eval_id = ev.eval_id
            self.last_event_s = ev.sim_time_s
            kind = event_kind_of(ev.description) if ev.filtered else None
            reason = self._reason(ev, kind)
            if reason is not None:
                edge = Edge(
                    ev.eval_id,
                    ev.sim_time_s,
                    ev.sim_time_s + ev.latency_ms / 1000.0,
                    ev.description,
                    reason,
                )
                self.pending.append(edge)
                new.append(edge)
                self.edges_seen += 1
                self._asked_s = ev.sim_time_s
                if kind is not None:
                    self._asked_kinds.add(kind)
            self.filtered = ev.filtered
        return new

    def due(self, now_s: float) -> list[Edge]:
        """Pop the pending edges whose effective time is <= ``now_s``, oldest first."""
        ready = [e for e in self.pending if e.effective_s <= now_s + EPS_S]
        self.pending = [e for e in self.pending if e.effective_s > now_s + EPS_S]
        return ready

    def take_all(self) -> list[Edge]:
        out, self.pending = self.pending, []
        return out

    def reset(self) -> None:
        self.filtered = False
        self.last_eval_id = -1
        self.last_event_s = float("-inf")
        self.pending.clear()
        self._asked_s = float("-inf")
        self._asked_kinds.clear()
