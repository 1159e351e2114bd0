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


def test_a_restarted_trigger_counting_from_0_again_is_heard_not_taken_for_late():
    """The trigger process restarts mid-episode: its eval_id goes back, its sim time does not.
    Its first filtered evaluation is a rise (its filter starts empty); a late evaluation of
    the old process, older than what was applied, is still stale."""
    tr = EdgeTracker()
    assert [e.eval_id for e in tr.observe([ev(i, True) for i in range(44)])] == [0]  # to 15.05 s
    edges = tr.observe([ev(0, False, t=18.3), ev(1, True, t=18.65)])
    assert [(e.eval_id, e.event_time_s, e.reason) for e in edges] == [(1, 18.65, "rise")]
    assert tr.restarts == 1 and tr.stale == 0
    assert tr.observe([ev(40, True, t=14.0)]) == [] and tr.stale == 1  # the old process's
    assert tr.observe([ev(2, True, t=19.0)]) == [] and tr.restarts == 1  # on, no new edge


def test_one_batch_across_a_restart_is_applied_in_time_order():
    tr = EdgeTracker()
    tr.observe([ev(i, False, t=i * 0.35) for i in range(44)])
    edges = tr.observe([ev(1, True, t=18.65), ev(44, True, t=15.4), ev(0, False, t=18.3)])
    # old 44 (15.4 s) rises first; the new process's 0 restarts the count, and its 1 rises
    assert [(e.eval_id, e.reason) for e in edges] == [(44, "rise"), (1, "rise")]
    assert tr.restarts == 1


def evd(i: int, filtered: bool, description: str, t: float | None = None) -> TriggerEvent:
    return ev(i, filtered, t).model_copy(update={"description": description})


def test_without_requery_rules_only_rising_edges_count():
    tr = EdgeTracker()
    evs = [evd(i, True, "static_obstacle (p=0.9)" if i < 20 else "hard_brake") for i in range(40)]
    assert [(e.eval_id, e.reason) for e in tr.observe(evs)] == [(0, "rise")]


def test_a_new_event_kind_while_the_trigger_stays_on_is_an_edge():
    tr = EdgeTracker(on_kind_change=True)
    descs = ["static_obstacle (p=0.90)"] * 3 + ["", "low-confidence unknown"] + ["hard_brake"] * 2
    descs += ["static_obstacle (p=0.80)", "cut_in"]
    edges = tr.observe([evd(i, True, d) for i, d in enumerate(descs)])
    # a description that names no kind is not a new kind; a kind already asked about is none
    assert [(e.eval_id, e.reason) for e in edges] == [(0, "rise"), (5, "kind"), (8, "kind")]
    assert edges[1].description == "hard_brake"


def test_a_persistent_anomaly_is_asked_again_every_requery_s():
    tr = EdgeTracker(requery_s=3.0)
    edges = tr.observe([evd(i, True, "slow_traffic", t=0.5 * i) for i in range(20)])  # 0..9.5 s
    assert [(e.event_time_s, e.reason) for e in edges] == [
        (0.0, "rise"),
        (3.0, "refresh"),
        (6.0, "refresh"),
        (9.0, "refresh"),
    ]
    # falling and rising again restarts the clock from the new rising edge
    more = tr.observe([evd(20, False, "", t=10.0), evd(21, True, "jaywalk", t=10.5)])
    assert [(e.event_time_s, e.reason) for e in more] == [(10.5, "rise")]
    assert tr.observe([evd(22, True, "jaywalk", t=13.0)]) == []


def test_a_kind_edge_restarts_the_refresh_clock():
    tr = EdgeTracker(requery_s=3.0, on_kind_change=True)
    evs = [evd(0, True, "cut_in", t=0.0), evd(1, True, "jaywalk", t=2.0)]
    evs += [evd(2, True, "jaywalk", t=4.0), evd(3, True, "jaywalk", t=5.0)]
    assert [(e.event_time_s, e.reason) for e in tr.observe(evs)] == [
        (0.0, "rise"),
        (2.0, "kind"),
        (5.0, "refresh"),
    ]


def test_a_gate_flickering_between_two_kinds_asks_once_for_each():
    tr = EdgeTracker(on_kind_change=True)
    descs = ["hard_brake", "slow_traffic", "hard_brake", "slow_traffic", "hard_brake"]
    edges = tr.observe([evd(i, True, d) for i, d in enumerate(descs)])
    assert [(e.eval_id, e.reason) for e in edges] == [(0, "rise"), (1, "kind")]
    # a new on-phase forgets the kinds asked about in the previous one
    more = tr.observe([evd(5, False, ""), evd(6, True, "jaywalk"), evd(7, True, "hard_brake")])
    assert [(e.eval_id, e.reason) for e in more] == [(6, "rise"), (7, "kind")]


def test_a_negative_requery_interval_is_refused():
    import pytest

    with pytest.raises(ValueError, match="requery_s"):
        EdgeTracker(requery_s=-1.0)
