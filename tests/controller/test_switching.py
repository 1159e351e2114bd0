"""sigma_t hold, latency gating (eq. 12) and the lockstep barrier bookkeeping."""

from __future__ import annotations

import pytest

from services.controller.lockstep import TickBook
from services.controller.switching import SustainedActivation
from shared.messages import (
    EgoState,
    LockstepAck,
    ObjectList,
    Strategy,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)
from tests.controller.canned import straight_route


def trig(t_s: float, filtered: bool, latency_ms: float = 0.0, eval_id: int = 0) -> TriggerEvent:
    return TriggerEvent(
        sim_time_s=t_s,
        eval_id=eval_id,
        raw=filtered,
        filtered=filtered,
        policy="pcset",
        latency_ms=latency_ms,
    )


def dec(t_s: float, s: Strategy, latency_ms: float) -> StrategyDecision:
    return StrategyDecision(
        sim_time_s=t_s, strategy=s, confidence=0.9, backend="test", latency_ms=latency_ms
    )


def test_nominal_until_anything_happens():
    sw = SustainedActivation(hold_s=2.0)
    a = sw.update(10.0)
    assert not a.sigma and a.strategy is None


def test_previous_configuration_stays_during_inference_latency():
    sw = SustainedActivation(hold_s=2.0)
    sw.on_trigger(trig(1.0, True, latency_ms=300))
    sw.on_decision(dec(1.3, Strategy.YIELD, latency_ms=1701))  # effective at 3.001
    assert sw.update(1.2).sigma is False  # the trigger itself is not effective before 1.3
    a = sw.update(1.3)
    assert a.sigma and a.strategy is None and a.pending == 1  # nominal still in force
    assert sw.update(3.0).strategy is None
    assert sw.update(3.01).strategy == Strategy.YIELD


def test_strategy_holds_while_triggered_and_for_the_hold_time_after():
    sw = SustainedActivation(hold_s=2.0)
    sw.on_trigger(trig(0.0, True))
    sw.on_decision(dec(0.0, Strategy.STOP, latency_ms=0.0))
    for i in range(1, 10):
        sw.on_trigger(trig(0.3 * i, True, eval_id=i))
    sw.on_trigger(trig(3.0, False, eval_id=10))  # filtered bit falls at 3.0
    assert sw.update(2.9).strategy == Strategy.STOP
    assert sw.update(4.9).strategy == Strategy.STOP  # held: 3.0 + 2.0 > 4.9
    a = sw.update(5.0)
    assert not a.sigma and a.strategy is None  # back to nominal


def test_late_decision_runs_for_the_minimum_hold():
    sw = SustainedActivation(hold_s=2.0)
    sw.on_trigger(trig(0.0, True))
    sw.on_trigger(trig(0.3, False))
    sw.on_decision(dec(0.0, Strategy.OVERTAKE, latency_ms=5000))  # arrives at 5.0
    assert sw.update(3.0).strategy is None  # the trigger's hold (0.3 + 2) expired
    assert sw.update(5.0).strategy == Strategy.OVERTAKE
    assert sw.update(6.9).strategy == Strategy.OVERTAKE
    assert sw.update(7.0).strategy is None


def test_newer_decision_replaces_the_active_one_and_order_is_by_effective_time():
    sw = SustainedActivation(hold_s=1.0)
    sw.on_trigger(trig(0.0, True))
    sw.on_decision(dec(0.2, Strategy.YIELD, latency_ms=100))  # effective 0.3
    sw.on_decision(dec(0.6, Strategy.FOLLOW, latency_ms=100))  # effective 0.7
    assert sw.update(0.5).strategy == Strategy.YIELD
    assert sw.update(1.0).strategy == Strategy.FOLLOW


def test_an_older_answer_that_arrives_later_does_not_replace_a_newer_one():
    """With measured latencies a slow answer to an earlier question can land after a quick
    answer to a later one: the later question saw newer data, so its answer stays."""
    sw = SustainedActivation(hold_s=1.0)
    sw.on_trigger(trig(0.0, True))
    sw.on_decision(dec(0.5, Strategy.STOP, latency_ms=1000))  # effective 1.5, asked first
    sw.on_decision(dec(0.6, Strategy.FOLLOW, latency_ms=100))  # effective 0.7
    assert sw.update(1.0).strategy == Strategy.FOLLOW
    assert sw.update(1.6).strategy == Strategy.FOLLOW  # the stale STOP was superseded
    # the same for the trigger: eval 0 (on, slow) must not undo eval 1 (off, quick)
    sw = SustainedActivation(hold_s=0.5)
    sw.on_trigger(trig(1.0, True, latency_ms=900, eval_id=0))  # effective 1.9
    sw.on_trigger(trig(1.35, False, latency_ms=50, eval_id=1))  # effective 1.4
    assert not sw.update(1.5).trigger_on
    assert not sw.update(2.0).trigger_on and not sw.update(2.0).sigma


def test_negative_hold_is_rejected():
    with pytest.raises(ValueError, match="hold_s"):
        SustainedActivation(hold_s=-1.0)


# --- lockstep barrier -----------------------------------------------------------------------
def _tick(k: int, ep: str = "ep1") -> WorldTick:
    return WorldTick(sim_time_s=0.05 * k, tick=k, dt_s=0.05, mode="lockstep", episode_id=ep)


def _ego(k: int) -> EgoState:
    return EgoState(sim_time_s=0.05 * k, tick=k, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=1.0)


def _ack(svc: str, k: int, published: int, ep: str = "ep1") -> LockstepAck:
    return LockstepAck(sim_time_s=0.05 * k, service=svc, tick=k, published=published, episode_id=ep)


def test_tick_waits_for_ego_objects_route_acks_and_counted_messages():
    book = TickBook(upstream=["trigger", "strategy"])
    t0 = _tick(0)
    assert book.begin_tick(t0)
    assert set(book.missing(t0)) == {"route", "ego", "objects", "ack:trigger", "ack:strategy"}
    book.add_route(straight_route())
    book.add_ego(_ego(0))
    book.add_objects(ObjectList(sim_time_s=0.0, tick=0))
    book.add_ack(_ack("trigger", 0, published=1))
    book.add_ack(_ack("strategy", 0, published=0))
    assert book.missing(t0) == ["trigger:0/1"]  # the ack counts an event not received yet
    book.add_trigger(trig(0.0, True))
    assert book.missing(t0) == []
    t1 = _tick(1)
    assert not book.begin_tick(t1)
    book.add_ego(_ego(1))
    book.add_objects(ObjectList(sim_time_s=0.05, tick=1))
    book.add_ack(_ack("trigger", 1, published=1))
    assert book.missing(t1) == ["ack:strategy"]


def _at_tick0(triggers: int = 0) -> tuple[TickBook, WorldTick]:
    """A book at tick 0 with its route, ego and objects, and both acks (the trigger's
    counting ``triggers`` events)."""
    book = TickBook(upstream=["trigger", "strategy"])
    t0 = _tick(0)
    book.begin_tick(t0)
    book.add_route(straight_route())
    book.add_ego(_ego(0))
    book.add_objects(ObjectList(sim_time_s=0.0, tick=0))
    book.add_ack(_ack("trigger", 0, published=triggers))
    book.add_ack(_ack("strategy", 0, published=0))
    return book, t0


def test_gaps_name_what_is_missing_and_what_the_upstream_acks_went_without():
    book, t0 = _at_tick0()
    assert book.gaps(t0) == []  # exact
    book.add_ack(_ack("trigger", 0, 0).model_copy(update={"gaps": ["objects", "camera"]}))
    assert book.gaps(t0) == ["trigger:objects", "trigger:camera"]
    t1 = _tick(1)
    book.begin_tick(t1)
    book.add_ego(_ego(1))
    book.add_objects(ObjectList(sim_time_s=0.05, tick=1))
    book.add_ack(_ack("trigger", 1, 0))
    # an ack of another episode's tick 1 says nothing about this one; strategy is missing
    book.add_ack(_ack("strategy", 1, 0, ep="other").model_copy(update={"gaps": ["tick"]}))
    assert book.gaps(t1) == ["ack:strategy"]


def test_a_lost_counted_message_is_not_waited_for_and_is_a_gap_of_its_episode():
    book, t0 = _at_tick0(triggers=2)  # the trigger counts two events: one comes, one is lost
    book.add_trigger(trig(0.0, True))
    assert book.missing(t0) == ["trigger:1/2"]
    book.lose("trigger")
    assert book.missing(t0) == [] and book.gaps(t0) == ["trigger:lost:1"]
    book.lose("decision")  # a stray payload that no ack counts: no gap
    assert book.gaps(t0) == ["trigger:lost:1"]
    with pytest.raises(ValueError, match="counted"):
        book.lose("ego")  # a tick's own inputs are waited for (stray bytes beside them)
    book.inputs(t0)
    book.mark_solved()
    book.lose("trigger")  # episode 2's first event, lost before its first tick is read
    assert book.begin_tick(_tick(0, ep="ep2"))
    assert book.lost == {"trigger": 1}  # counted per episode, its own kept


def _next_tick(book: TickBook, k: int) -> WorldTick:
    """Solve the last tick and begin tick k with its ego state and acks (not its objects)."""
    book.inputs(book.last_tick)
    book.mark_solved()
    tick = _tick(k)
    book.begin_tick(tick)
    book.add_ego(_ego(k))
    for svc in ("trigger", "strategy"):
        book.add_ack(_ack(svc, k, 0))
    return tick


def test_a_tick_input_that_did_not_decode_is_not_waited_for_and_is_a_gap():
    """A world that sends tick 1's objects malformed: tick 1 goes without them at once (not
    after the lockstep timeout); once a valid one has come, a missing one is waited for."""
    book, _ = _at_tick0()

    def solve(k: int, objects: bool) -> WorldTick:
        tick = _next_tick(book, k)
        if objects:
            book.add_objects(ObjectList(sim_time_s=0.05 * k, tick=k))
        return tick

    t1 = solve(1, objects=False)
    assert book.waits_for(t1) == ["objects"]  # late: waited for
    book.lose_input("objects", 1)  # it came, malformed
    assert book.waits_for(t1) == [] and book.missing(t1) == ["objects"]
    assert book.gaps(t1) == ["objects:lost"]  # solved without them, and said so
    t2 = solve(2, objects=True)  # a valid one again
    assert book.waits_for(t2) == [] and book.gaps(t2) == []
    t3 = solve(3, objects=False)
    assert book.waits_for(t3) == ["objects"]  # late again, not malformed: waited for
    with pytest.raises(ValueError, match="tick input"):
        book.lose_input("route", 1)


def test_a_lost_tick_input_is_that_ticks_own_not_the_next_whose_input_trails_its_tick():
    """Topics arrive on separate threads: tick 2's valid objects may come after its
    WorldTick. Tick 1's malformed ones must not spare tick 2 the wait for them (it was
    solved without them and said ``objects:lost``, as this CI run once saw)."""
    book, _ = _at_tick0()
    t1 = _next_tick(book, 1)
    book.lose_input("objects", 1)
    assert book.waits_for(t1) == [] and book.gaps(t1) == ["objects:lost"]
    t2 = _next_tick(book, 2)  # its objects not here yet
    assert book.waits_for(t2) == ["objects"]  # waited for
    book.add_objects(ObjectList(sim_time_s=0.1, tick=2))
    assert book.waits_for(t2) == [] and book.gaps(t2) == []


def test_a_malformed_payload_of_no_readable_tick_spares_no_tick_its_wait():
    """A stray payload that is not even a map (or has no tick) may have come before the
    tick's valid one or instead of it; its WorldTick may come before either: the tick's input
    is waited for as usual (its arrival, or the wait's end, decides), so a stray payload
    cannot turn a valid input that trails its tick into a gap."""
    book, _ = _at_tick0()
    t1 = _next_tick(book, 1)
    book.lose_input("objects", None)  # b"\x00not msgpack", say
    assert book.waits_for(t1) == ["objects"]
    book.add_objects(ObjectList(sim_time_s=0.05, tick=1))  # the valid one, after its tick
    assert book.waits_for(t1) == [] and book.gaps(t1) == []
    book.lose_input("objects", 2)  # a readable one of the next tick: that tick's own only
    assert book.gaps(t1) == [] and book.undecoded["objects"] == {2}


def test_an_ack_stamped_with_another_time_or_episode_is_ignored_and_says_why():
    book, t0 = _at_tick0()
    assert book.ignored_acks(t0) == {}
    t1 = _tick(1)
    book.begin_tick(t1)
    book.add_ego(_ego(1))
    book.add_objects(ObjectList(sim_time_s=0.05, tick=1))
    # a replacement trigger that stamps the time of the data before the tick's
    book.add_ack(_ack("trigger", 1, 0).model_copy(update={"sim_time_s": 0.0}))
    book.add_ack(_ack("strategy", 1, 0, ep="other"))
    why = book.ignored_acks(t1)
    assert set(why) == {"trigger", "strategy"}
    assert "sim_time_s 0 is not the tick's 0.05" in why["trigger"]
    assert "episode_id 'other' is not the tick's 'ep1'" in why["strategy"]
    assert set(book.missing(t1)) == {"ack:trigger", "ack:strategy"}  # waited for, not taken


def test_empty_upstream_waits_for_world_data_only():
    book = TickBook(upstream=[])
    t0 = _tick(0)
    book.begin_tick(t0)
    book.add_route(straight_route())
    book.add_ego(_ego(0))
    book.add_objects(ObjectList(sim_time_s=0.0, tick=0))
    assert book.missing(t0) == []


def test_new_episode_ignores_stale_inputs_of_the_previous_one():
    book = TickBook(upstream=["trigger"])
    book.begin_tick(_tick(0))
    for k in range(40):
        book.add_ego(_ego(k))
        book.add_ack(_ack("trigger", k, published=1))
    book.add_trigger(trig(1.0, True))
    assert book.activation(1.0).sigma
    # episode 2 starts; tick 0 data of episode 1 is still in the book
    t0 = _tick(0, ep="ep2")
    assert book.begin_tick(t0)
    assert book.received("trigger") == 0
    assert not book.activation(0.0).sigma
    book.add_ack(_ack("trigger", 0, published=0, ep="ep2"))
    assert "ack:trigger" not in book.missing(t0)
    stale = _tick(20, ep="ep2").model_copy(update={"sim_time_s": 0.05 * 20 + 5.0})
    assert "ego" in book.missing(stale)  # same tick number, other sim time: not this episode


def _solve_episode(book: TickBook, ep: str, ticks: int) -> None:
    book.begin_tick(_tick(0, ep))
    book.add_route(straight_route())
    for k in range(ticks):
        book.begin_tick(_tick(k, ep))
        book.add_ego(_ego(k))
        book.add_objects(ObjectList(sim_time_s=0.05 * k, tick=k))
        book.add_ack(_ack("trigger", k, published=0, ep=ep))
        book.inputs(_tick(k, ep))  # as the node does: inputs taken, solved, marked
        book.mark_solved()


def test_a_new_episode_is_not_solved_with_the_last_ones_world_data():
    """Episode 1 was short, so its tick 0 is still stored, with the same tick number and sim
    time as episode 2's: it must not stand in for episode 2's (ordering across keys)."""
    book = TickBook(upstream=["trigger"])
    _solve_episode(book, "ep1", 10)
    t0 = _tick(0, ep="ep2")
    assert book.begin_tick(t0)
    assert {"ego", "objects"} <= set(book.missing(t0))  # episode 1's tick 0 is gone
    assert book.inputs(t0)[0] is None  # and is not the newest ego either
    mine = _ego(0).model_copy(update={"x_m": 5.0})
    book.add_ego(mine)
    book.add_objects(ObjectList(sim_time_s=0.0, tick=0))
    assert book.ego_for(t0) is mine


def test_episode_two_keeps_its_own_data_that_came_before_its_first_tick():
    book = TickBook(upstream=["trigger"])
    _solve_episode(book, "ep1", 10)
    mine = _ego(0).model_copy(update={"x_m": 5.0})
    book.add_ego(mine)  # episode 2's, published before its WorldTick
    book.add_objects(ObjectList(sim_time_s=0.0, tick=0))
    book.add_route(straight_route())
    t0 = _tick(0, ep="ep2")
    assert book.begin_tick(t0)
    assert book.ego_for(t0) is mine and book.route is not None


def test_what_arrives_while_the_last_tick_is_solved_belongs_to_the_next_episode():
    """The last command is out before the solve is marked: episode 2's route and first event
    can arrive in between, and must not be dropped as episode 1's."""
    book = TickBook(upstream=["trigger"])
    _solve_episode(book, "ep1", 9)
    t9 = _tick(9, "ep1")
    book.begin_tick(t9)
    book.add_ego(_ego(9))
    book.add_objects(ObjectList(sim_time_s=0.45, tick=9))
    book.inputs(t9)
    new_route = straight_route()
    book.add_route(new_route)  # episode 2's, during episode 1's last solve
    book.add_trigger(trig(0.0, True))
    book.mark_solved()
    assert book.begin_tick(_tick(0, ep="ep2"))
    assert book.route is new_route and book.received("trigger") == 1


def test_a_late_answer_to_the_last_episode_is_no_input_of_the_next():
    """Published after episode 1's last solve (the student answering its final seconds), a
    decision and an event of sim time 0.45 s are not episode 2's (which starts at 0)."""
    book = TickBook(upstream=["trigger", "strategy"])
    _solve_episode(book, "ep1", 10)
    book.add_trigger(trig(0.45, True))
    book.add_decision(dec(0.45, Strategy.STOP, latency_ms=0.0))
    book.add_trigger(trig(0.0, False))  # episode 2's first evaluation, already here
    assert book.begin_tick(_tick(0, ep="ep2"))
    assert book.received("trigger") == 1 and book.received("strategy") == 0
    assert book.activation(1.0).strategy is None
