"""The Zenoh side over real sessions on the test router: lockstep and realtime trigger edges,
the lockstep acks, and the strategy/query queryable."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random

import pytest

from services.strategy.config import StrategySettings
from services.strategy.engine import StrategyEngine
from services.strategy.images import encode_jpeg
from services.strategy.node import StrategyNode
from services.strategy.synthetic import synthetic_image
from shared.bus import Bus, QueryError
from shared.codec import encode
from shared.messages import (
    STRATEGIES,
    CameraFrame,
    CameraFrames,
    CameraRequest,
    EgoState,
    LockstepAck,
    ObjectList,
    StrategyDecision,
    StrategyQuery,
    TriggerEvent,
    WorldTick,
)
from tests.support.waiting import announced, until

DT = 0.05


def frame(k: int) -> CameraFrame:
    data = encode_jpeg(synthetic_image(k % 6, random.Random(k)))
    return CameraFrame(sim_time_s=k * DT, tick=k, encoding="jpeg", width=128, height=96, data=data)


def ego(k: int) -> EgoState:
    return EgoState(sim_time_s=k * DT, tick=k, x_m=k * 0.2, y_m=0, yaw_rad=0, speed_mps=4.0)


def objects(k: int) -> ObjectList:
    return ObjectList(sim_time_s=k * DT, tick=k)


def event(i: int, t: float, filtered: bool, latency_ms: float = 100.0) -> TriggerEvent:
    return TriggerEvent(
        sim_time_s=t,
        eval_id=i,
        raw=filtered,
        filtered=filtered,
        description=f"ev{i}",
        policy="pcset",
        latency_ms=latency_ms,
    )


def play_tick(
    bus: Bus,
    tick: int,
    episode: str,
    events: list[TriggerEvent],
    published: int,
    camera: str = "stream",
) -> int:
    """Play world and trigger for one lockstep tick; the trigger's new event count.
    ``camera="query"``: no frame is published (the test serves them on request)."""
    k = bus.keys
    if camera == "stream":
        bus.publish(k.camera, frame(tick))
    bus.publish(k.ego, ego(tick))
    bus.publish(k.objects, objects(tick))
    t = tick * DT
    bus.publish(
        k.tick,
        WorldTick(
            sim_time_s=t, tick=tick, dt_s=DT, mode="lockstep", episode_id=episode, camera=camera
        ),
    )
    for ev in events:
        bus.publish(k.trigger, ev)
    published += len(events)
    ack = LockstepAck(
        sim_time_s=t, service="trigger", tick=tick, published=published, episode_id=episode
    )
    bus.publish(k.lockstep("trigger"), ack)
    return published


async def started(node_bus: Bus, observer: Bus) -> None:
    """Once a node's ``run`` (a task just created) has declared its subscriptions and
    queryable, announce it and wait until ``observer`` sees it: from then on what ``observer``
    publishes or asks reaches the node."""
    # run() calls start() first, synchronously: once a declaration is seen, all were made
    await until(lambda: node_bus.declared_at is not None, "the node's subscriptions declared")
    await announced(node_bus, observer, "strategy")


@contextlib.asynccontextmanager
async def running_node(observer: Bus, zenoh_settings, student_ckpt, **overrides):
    """A StrategyNode on its own Zenoh session, with the tiny student, paper latencies;
    yielded once what ``observer`` (the test's bus) publishes reaches it."""
    settings = StrategySettings(
        checkpoint_path=student_ckpt,
        latency_profile="paper",
        zenoh=zenoh_settings,
        **{"wait_timeout_s": 3.0, **overrides},
    )
    engine = StrategyEngine(settings)
    await engine.start()
    stop = asyncio.Event()
    async with Bus(zenoh_settings, service="strategy") as b:
        node = StrategyNode(b, engine, settings)
        task = asyncio.create_task(node.run(stop))
        await started(b, observer)
        yield node
        stop.set()
        await task
    await engine.stop()


@pytest.fixture
async def service(bus, zenoh_settings, student_ckpt):
    async with running_node(bus, zenoh_settings, student_ckpt, requery_s=0.0) as node:
        yield node


async def test_lockstep_persistent_anomaly_is_asked_again(bus, zenoh_settings, student_ckpt):
    """The trigger stays on for 1 s with one kind, then names another: a decision on the rising
    edge, refreshes every requery_s (0.3 s of sim time), and one for the new kind."""
    k = bus.keys
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    async with running_node(bus, zenoh_settings, student_ckpt, requery_s=0.3) as node:
        published = 0
        for tick in range(26):  # one evaluation every 2 ticks (0.1 s), on from tick 2
            evs = []
            if tick % 2 == 0:
                kind = "static_obstacle (p=0.9)" if tick < 16 else "hard_brake (p=0.9)"
                ev = event(tick // 2, tick * DT, tick >= 2, latency_ms=0.0)
                evs = [ev.model_copy(update={"description": kind})]
            published = play_tick(bus, tick, "ep-rq", evs, published)
            ack = await acks.get(timeout_s=10)
        assert ack.published == 5  # the decisions of the whole episode, counted by the node
        got = [await decisions.get(timeout_s=10) for _ in range(5)]
        assert decisions.pending() == 0
        # rise at 0.1 s; refresh at 0.4, 0.7; kind change at 0.8 (hard_brake); refresh at 1.1
        assert [round(d.sim_time_s, 2) for d in got] == [0.1, 0.4, 0.7, 0.8, 1.1]
        assert node.tracker.edges_seen == 5


async def test_lockstep_rising_edge_gives_exactly_one_decision(bus, service):
    k = bus.keys
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    # evaluations: 0 at tick 0 (off), 1 at tick 2 (on: the edge, effective 0.1 + 0.1 = 0.2 s =
    # tick 4), 2 at tick 4 (still on: no new edge), 3 at tick 6 (off)
    schedule = {
        0: [event(0, 0.0, False)],
        2: [event(1, 0.1, True)],
        4: [event(2, 0.2, True)],
        6: [event(3, 0.3, False)],
    }
    published = 0
    for tick in range(8):
        published = play_tick(bus, tick, "ep1", schedule.get(tick, []), published)
        ack = await acks.get(timeout_s=10)
        assert (ack.service, ack.tick, ack.episode_id) == ("strategy", tick, "ep1")
        assert ack.published == (1 if tick >= 4 else 0), tick
    d = await decisions.get(timeout_s=10)
    assert d.trigger_eval_id == 1 and d.sim_time_s == pytest.approx(4 * DT)
    assert d.latency_ms == 1701.0 and d.backend == "compact" and d.strategy in STRATEGIES
    assert decisions.pending() == 0  # exactly one (the acks counted one, up to the last tick)
    assert service.engine.current == d.strategy


async def test_lockstep_camera_query_asks_for_the_edge_tick_frame_only(bus, service):
    """Frames on request: the edge at tick 4 is answered with tick 4's frame, asked for once,
    and the decision is the one the streamed frame gives."""
    k = bus.keys
    asked: list[list[int]] = []

    async def serve(req: CameraRequest) -> CameraFrames:
        asked.append(req.ticks)
        return CameraFrames(sim_time_s=0.0, episode_id=req.episode_id, frames=[frame(4)])

    bus.serve(k.camera_query, CameraRequest, serve)
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    got = {}
    for camera in ("stream", "query"):
        published = 0
        for tick in range(6):
            evs = [event(1, 0.1, True)] if tick == 2 else []
            published = play_tick(bus, tick, f"ep-{camera}", evs, published, camera=camera)
            assert (await acks.get(timeout_s=10)).tick == tick
        got[camera] = await decisions.get(timeout_s=10)
    assert asked == [[4]] and service.frames_queried == 1
    same = ("strategy", "confidence", "sim_time_s", "trigger_eval_id")
    assert [getattr(got["query"], f) for f in same] == [getattr(got["stream"], f) for f in same]


async def test_lockstep_camera_query_without_a_world_skips_the_edge_and_acks(bus, service):
    """Nobody serves frames: the edge is not answered (no frame at all), counted, and every
    tick is still acked without waiting for a frame that cannot come."""
    k = bus.keys
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    published = 0
    for tick in range(6):
        evs = [event(1, 0.1, True)] if tick == 2 else []
        published = play_tick(bus, tick, "ep-nocam", evs, published, camera="query")
        ack = await acks.get(timeout_s=10)
        assert ack.tick == tick and ack.published == 0
        # the edge (effective at tick 4) went without its frame: that tick is not exact
        assert ack.gaps == (["camera", "edge inputs"] if tick == 4 else []), tick
    assert decisions.pending() == 0  # (the acks counted none, up to the last tick)
    assert service.camera_query_errors == 1 and service.skipped == 1


async def test_lockstep_wait_that_runs_out_is_named_in_the_ack(bus, zenoh_settings, student_ckpt):
    """The trigger's ack counts an event that never comes: after the wait the node acks
    anyway (the chain goes on) and says what the tick went without."""
    k = bus.keys
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    # long enough that the inputs that do come are never given up on (only the lost event)
    wait_s = 2.0
    async with running_node(bus, zenoh_settings, student_ckpt, wait_timeout_s=wait_s):
        published = play_tick(bus, 0, "ep-gap", [], 0)
        assert (await acks.get(timeout_s=10)).gaps == []
        bus.publish(k.ego, ego(1))
        bus.publish(k.objects, objects(1))
        bus.publish(
            k.tick, WorldTick(sim_time_s=DT, tick=1, dt_s=DT, mode="lockstep", episode_id="ep-gap")
        )
        lost = LockstepAck(
            sim_time_s=DT, service="trigger", tick=1, published=published + 1, episode_id="ep-gap"
        )
        bus.publish(k.lockstep("trigger"), lost)
        ack = await acks.get(timeout_s=10 + wait_s)
        assert (ack.tick, ack.published) == (1, 0)
        assert ack.gaps == ["trigger events"]
        play_tick(bus, 2, "ep-gap", [], published + 1)  # the count goes on as the trigger's
        ack = await acks.get(timeout_s=10 + wait_s)
        assert (ack.tick, ack.gaps) == (2, ["trigger events"])  # still one short


async def test_lockstep_does_not_wait_for_inputs_that_arrived_but_did_not_decode(
    bus, zenoh_settings, student_ckpt
):
    """A counted event and a frame that do not decode will never come: the node acks at
    once (a 30 s wait would otherwise run out on every later tick) and names them lost."""
    k = bus.keys
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    async with running_node(bus, zenoh_settings, student_ckpt, wait_timeout_s=30.0, requery_s=0.0):
        # the episode's first event is lost before its first ack (which starts the episode)
        bus.put_raw(k.trigger, encode(ego(0)))  # the trigger counts it; it is no event
        published = play_tick(bus, 0, "ep-lost", [], 1)
        assert (await acks.get(timeout_s=10)).gaps == ["trigger:lost:1"]
        bus.put_raw(k.trigger, encode(ego(1)))
        published = play_tick(bus, 1, "ep-lost", [], published + 1)
        assert (await acks.get(timeout_s=10)).gaps == ["trigger:lost:2"]
        # tick 2: a rising edge, and tick 2's frame does not decode
        bus.put_raw(k.camera, b"\xc1 not msgpack")
        bus.publish(k.ego, ego(2))
        bus.publish(k.objects, objects(2))
        bus.publish(
            k.tick,
            WorldTick(sim_time_s=2 * DT, tick=2, dt_s=DT, mode="lockstep", episode_id="ep-lost"),
        )
        bus.publish(k.trigger, event(1, 2 * DT, True, latency_ms=0.0))
        bus.publish(
            k.lockstep("trigger"),
            LockstepAck(
                sim_time_s=2 * DT,
                service="trigger",
                tick=2,
                published=published + 1,
                episode_id="ep-lost",
            ),
        )
        ack = await acks.get(timeout_s=10)
        assert ack.gaps == ["trigger:lost:2", "frame:lost"] and ack.published == 1
        d = await decisions.get(timeout_s=10)  # answered with tick 1's frame
        assert d.trigger_eval_id == 1


async def test_lockstep_waits_for_late_trigger_events(bus, zenoh_settings, student_ckpt):
    """The ack counts 1 event that arrives after it: the node waits for it before acking."""
    k = bus.keys
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    # a wait that cannot run out however slowly this test goes on
    async with running_node(
        bus, zenoh_settings, student_ckpt, wait_timeout_s=60.0, requery_s=0.0
    ) as node:
        bus.publish(k.camera, frame(0))
        bus.publish(k.ego, ego(0))
        bus.publish(k.objects, objects(0))
        bus.publish(k.tick, WorldTick(sim_time_s=0.0, tick=0, dt_s=DT, mode="lockstep"))
        bus.publish(
            k.lockstep("trigger"),
            LockstepAck(sim_time_s=0.0, service="trigger", tick=0, published=1),
        )
        await until(lambda: node.last_ack_tick == 0, "the node took the trigger's ack")
        assert node.received == 0 and acks.pending() == 0  # waiting for the counted event
        bus.publish(k.trigger, event(0, 0.0, True, latency_ms=0.0))
        ack = await acks.get(timeout_s=10)
        # the only ack counts the late event: it was not sent before the event came
        assert (ack.tick, ack.published, ack.gaps) == (0, 1, [])
        d = await decisions.get(timeout_s=10)
        assert d.trigger_eval_id == 0 and d.sim_time_s == 0.0


def has_tick(node: StrategyNode, tick: int) -> bool:
    """The node has every input of ``tick``: its WorldTick (hence its mode), frame, ego
    state and objects (each topic arrives on its own)."""
    stores = (node.tick_times, node.frames, node.egos, node.objects)
    return all(tick in store for store in stores)


async def test_realtime_edge_is_answered_on_arrival(bus, service):
    k = bus.keys
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    bus.publish(k.tick, WorldTick(sim_time_s=1.0, tick=20, dt_s=DT, mode="realtime"))
    bus.publish(k.camera, frame(20))
    bus.publish(k.ego, ego(20))
    bus.publish(k.objects, objects(20))
    # (until the node has seen a realtime tick it takes events as lockstep ones)
    await until(lambda: has_tick(service, 20), "tick 20's inputs at the node")
    for i, on in enumerate([False, True, True, True]):
        bus.publish(k.trigger, event(i, 1.0 + 0.3 * i, on))
    d = await decisions.get(timeout_s=10)
    assert d.trigger_eval_id == 1 and d.sim_time_s == pytest.approx(20 * DT)
    await until(lambda: service.tracker.last_eval_id == 3, "every event at the node")
    # the bit stayed on: no other edge, so no other decision
    assert service.tracker.edges_seen == 1 and decisions.pending() == 0
    assert service.tracker.pending == []  # answered edges are not kept


async def test_realtime_new_episode_forgets_the_last_ones_inputs_and_trigger_state(bus, service):
    """The last episode reached tick 500 with the trigger on; the new one starts at tick 10.
    Its first edge is a rise and is answered with tick 10's frame, not tick 500's."""
    k = bus.keys
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")

    def world(tick: int, episode: str) -> None:
        bus.publish(
            k.tick,
            WorldTick(
                sim_time_s=tick * DT, tick=tick, dt_s=DT, mode="realtime", episode_id=episode
            ),
        )
        bus.publish(k.camera, frame(tick))
        bus.publish(k.ego, ego(tick))
        bus.publish(k.objects, objects(tick))

    world(500, "ep-a")
    await until(lambda: has_tick(service, 500), "tick 500's inputs at the node")
    bus.publish(k.trigger, event(0, 25.0, True))
    first = await decisions.get(timeout_s=10)
    assert first.sim_time_s == pytest.approx(500 * DT)
    world(10, "ep-b")
    await until(lambda: has_tick(service, 10), "tick 10's inputs at the node")
    assert 500 not in service.frames and 500 not in service.egos
    bus.publish(k.trigger, event(7, 24.8, True))  # the last episode's, arriving late
    await until(lambda: service.dropped_at_restart == 1, "the late event dropped")
    bus.publish(k.trigger, event(0, 0.5, True))  # the trigger restarted too: a rise
    d = await decisions.get(timeout_s=10)
    assert d.trigger_eval_id == 0 and d.sim_time_s == pytest.approx(10 * DT)


async def test_realtime_edge_without_its_frame_is_not_answered_with_an_old_one(bus, service):
    """Camera mode query: tick 80's frame cannot be had. The only frame held is tick 20's,
    3 s old: the edge is skipped (as in lockstep), not answered with it."""
    from shared.messages import CameraFrames, CameraRequest

    k = bus.keys

    async def serve(req: CameraRequest) -> CameraFrames:
        frames = [frame(t) for t in req.ticks if t == 20]  # only tick 20 is ever had
        return CameraFrames(sim_time_s=0.0, episode_id=req.episode_id, frames=frames)

    bus.serve(k.camera_query, CameraRequest, serve)
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")

    def world(t: int) -> None:
        tick = WorldTick(
            sim_time_s=t * DT, tick=t, dt_s=DT, mode="realtime", episode_id="ep", camera="query"
        )
        bus.publish(k.tick, tick)
        bus.publish(k.ego, ego(t))
        bus.publish(k.objects, objects(t))

    world(20)
    await until(lambda: 20 in service.egos and 20 in service.tick_times, "tick 20")
    bus.publish(k.trigger, event(0, 1.0, True))
    first = await decisions.get(timeout_s=10)
    assert first.sim_time_s == pytest.approx(20 * DT)
    bus.publish(k.trigger, event(1, 1.3, False))
    world(80)
    await until(lambda: 80 in service.egos and 80 in service.tick_times, "tick 80")
    bus.publish(k.trigger, event(2, 4.0, True))
    await until(lambda: service.skipped == 1, "the edge skipped")
    assert service.camera_query_errors == 1 and decisions.pending() == 0


async def test_queryable_answers_a_strategy_query(bus, service):
    q = StrategyQuery(sim_time_s=2.5, image=frame(3), ego=ego(3), description="cut-in")
    d = await bus.query(bus.keys.strategy_query, q, StrategyDecision, timeout_s=10)
    assert d.sim_time_s == 2.5 and d.backend == "compact" and d.latency_ms == 1701.0
    bad = StrategyQuery(sim_time_s=0, image=frame(3), ego=ego(3), backend="oracle")
    with pytest.raises(QueryError, match="unknown backend 'oracle'"):
        await bus.query(bus.keys.strategy_query, bad, StrategyDecision, timeout_s=10)
    small = encode_jpeg(synthetic_image(0, random.Random(0)).resize((64, 48)))
    other = CameraFrame(sim_time_s=0, tick=2, encoding="jpeg", width=64, height=48, data=small)
    mixed = StrategyQuery(sim_time_s=0, image=frame(3), clip=[frame(3), other], ego=ego(3))
    with pytest.raises(QueryError, match=r"clip\[1\]: wrong size 64x48"):
        await bus.query(bus.keys.strategy_query, mixed, StrategyDecision, timeout_s=10)
    d = await bus.query(bus.keys.strategy_query, q, StrategyDecision, timeout_s=10)
    assert d.sim_time_s == 2.5  # and it still answers


async def test_malformed_bus_input_is_dropped_counted_and_shown_in_metrics(bus, service):
    registry = service.engine.metrics.registry

    def dropped(key: str) -> float | None:
        return registry.get_sample_value("eamp_strategy_bus_dropped", {"topic": key})

    keys = (bus.keys.ego, bus.keys.camera, bus.keys.objects, bus.keys.strategy_query)
    assert [dropped(k) for k in keys] == [0.0] * 4  # every key it reads, before any drop
    bus.put_raw(bus.keys.ego, b"\xc1 not msgpack")
    bus.put_raw(bus.keys.camera, encode(ego(3)))  # msgpack, another schema
    bus.put_raw(bus.keys.camera, b"")
    await until(
        lambda: dropped(bus.keys.camera) == 2.0 and dropped(bus.keys.ego) == 1.0,
        "the malformed samples counted",
    )
    assert [dropped(k) for k in keys] == [1.0, 2.0, 0.0, 0.0]
    q = StrategyQuery(sim_time_s=2.5, image=frame(3), ego=ego(3), description="cut-in")
    d = await bus.query(bus.keys.strategy_query, q, StrategyDecision, timeout_s=10)
    assert d.sim_time_s == 2.5  # still serving


async def test_a_query_at_fault_is_refused_and_counted_not_logged_as_a_failure(
    bus, service, caplog
):
    caplog.set_level(logging.WARNING)
    registry = service.engine.metrics.registry
    bad = CameraFrame(sim_time_s=0, tick=3, encoding="jpeg", width=128, height=96, data=b"nope")
    with pytest.raises(QueryError, match="ImageError: image: not a JPEG or PNG"):
        q = StrategyQuery(sim_time_s=0, image=bad, ego=ego(3))
        await bus.query(bus.keys.strategy_query, q, StrategyDecision, timeout_s=10)
    with pytest.raises(QueryError, match="unknown backend 'oracle'"):
        q = StrategyQuery(sim_time_s=0, image=frame(3), ego=ego(3), backend="oracle")
        await bus.query(bus.keys.strategy_query, q, StrategyDecision, timeout_s=10)
    for reason in ("image", "backend"):
        labels = {"source": "query", "reason": reason}
        assert registry.get_sample_value("eamp_strategy_rejected_total", labels) == 1.0
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert sum("refused" in r.getMessage() for r in caplog.records) == 2


async def test_without_a_student_edges_are_not_answered_but_ticks_are_acked(
    bus, zenoh_settings, tmp_path
):
    settings = StrategySettings(checkpoint_path=tmp_path / "none.pt", zenoh=zenoh_settings)
    engine = StrategyEngine(settings)
    await engine.start()
    stop = asyncio.Event()
    async with Bus(zenoh_settings, service="strategy") as b:
        node = StrategyNode(b, engine, settings)
        task = asyncio.create_task(node.run(stop))
        k = bus.keys
        decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
        acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
        await started(b, bus)
        bus.publish(k.camera, frame(0))
        bus.publish(k.ego, ego(0))
        bus.publish(k.objects, objects(0))
        bus.publish(k.tick, WorldTick(sim_time_s=0.0, tick=0, dt_s=DT, mode="lockstep"))
        bus.publish(k.trigger, event(0, 0.0, True, latency_ms=0.0))
        bus.publish(
            k.lockstep("trigger"),
            LockstepAck(sim_time_s=0.0, service="trigger", tick=0, published=1),
        )
        ack = await acks.get(timeout_s=10)
        assert ack.published == 0 and node.skipped == 1  # (published: none this episode)
        assert ack.gaps == ["answer"]  # the tick went on without its decision
        assert decisions.pending() == 0  # never a made-up strategy
        stop.set()
        await task
    await engine.stop()


@pytest.mark.parametrize("episode_ids", [("ep-a", "ep-b"), ("", "")])
async def test_each_episode_counts_its_own_decisions(bus, service, episode_ids):
    """A second episode (new id, or ticks restarting at 0) resets edges and counts."""
    k = bus.keys
    decisions = bus.subscribe(k.decision, StrategyDecision, "queue")
    acks = bus.subscribe(k.lockstep("strategy"), LockstepAck, "queue")
    for episode in episode_ids:
        published = 0
        for tick in range(3):
            events = [event(0, tick * DT, True, latency_ms=0.0)] if tick == 1 else []
            published = play_tick(bus, tick, episode, events, published)
            ack = await acks.get(timeout_s=10)
            assert (ack.tick, ack.published) == (tick, 1 if tick >= 1 else 0)
        d = await decisions.get(timeout_s=10)
        assert d.trigger_eval_id == 0 and d.sim_time_s == pytest.approx(DT)
    assert decisions.pending() == 0
