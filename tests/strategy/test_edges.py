"""Rising-edge bookkeeping of the filtered trigger bit (pure)."""

from __future__ import annotations

from services.strategy.edges import EdgeTracker
from shared.messages import TriggerEvent


def ev(i: int, filtered: bool, t: float | None = None, latency_ms: float = 333.0) -> TriggerEvent:
    return TriggerEvent(
        sim_time_s=i * 0.35 if t is None else t,
        eval_id=i,
        raw=filtered,
        filtered=filtered,
        policy="pcset",
        latency_ms=latency_ms,
    )


def test_edges_in_eval_order_whatever_the_arrival_order():
    tr = EdgeTracker()
    new = tr.observe([ev(2, True), ev(0, False), ev(1, True), ev(3, False), ev(4, True)])
    assert [e.eval_id for e in new] == [1, 4]
    assert new[0].effective_s == 0.35 + 0.333


def test_an_edge_is_due_once_at_its_effective_time():
    tr = EdgeTracker()
    tr.observe([ev(0, True, t=1.0, latency_ms=500.0)])
    assert tr.due(1.45) == []
    assert [e.eval_id for e in tr.due(1.5)] == [0]
    assert tr.due(10.0) == []


def test_late_and_repeated_evaluations_are_ignored_and_counted():
    tr = EdgeTracker()
    tr.observe([ev(0, False), ev(1, True)])
    assert tr.observe([ev(1, True), ev(0, False)]) == [] and tr.stale == 2
    tr.reset()
    assert [e.eval_id for e in tr.observe([ev(0, True)])] == [0]
