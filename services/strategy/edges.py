"""Rising-edge bookkeeping of the filtered trigger bit (pure; the node feeds it).

An edge is the first evaluation whose ``filtered`` bit is 1 after one that was 0. It becomes
*due* at its effective time (event sim time + trigger latency) and is handed out exactly once.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from shared.messages import TriggerEvent

EPS_S = 1e-9


@dataclass(frozen=True)
class Edge:
    eval_id: int
    event_time_s: float
    effective_s: float
    description: str


@dataclass
class EdgeTracker:
    """Feed events in any order per batch; they are applied in ``eval_id`` order."""

    filtered: bool = False
    last_eval_id: int = -1
    pending: list[Edge] = field(default_factory=list)
    edges_seen: int = 0
    stale: int = 0

    def observe(self, events: Iterable[TriggerEvent]) -> list[Edge]:
        """Apply new events; return the rising edges they contain (also queued as pending)."""
        new = []
        for ev in sorted(events, key=lambda e: e.eval_id):
            if ev.eval_id <= self.last_eval_id:
                self.stale += 1  # a late or repeated evaluation cannot change the past
                continue
            self.last_eval_id = ev.eval_id
            if ev.filtered and not self.filtered:
                edge = Edge(
                    ev.eval_id,
                    ev.sim_time_s,
                    ev.sim_time_s + ev.latency_ms / 1000.0,
                    ev.description,
                )
                self.pending.append(edge)
                new.append(edge)
                self.edges_seen += 1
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
        self.pending.clear()
