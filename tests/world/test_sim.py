"""World: determinism, snapshot/restore, collisions, departures, outcome, perception, route."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from services.world.autopilot import PurePursuit
from services.world.sim import World
from shared.messages import ObjectClass, Strategy, StrategyDecision, TriggerEvent
from tests.world.helpers import make_world


def trajectory_hash(world: World, ticks: int) -> str:
    h = hashlib.sha256()
    pp = PurePursuit(world.route(), 3.8)
    for _ in range(ticks):
        world.step(*pp.command(world.ego_state()))
        h.update(world.state_digest().encode())
        h.update(world.perceive().model_dump_json().encode())
    return h.hexdigest()


@pytest.mark.parametrize("name", ["logistics-hard", "highway-brake", "keyframes"])
def test_same_seed_bit_identical(name):
    a = trajectory_hash(World.from_scenario(name, 3), 160)
    b = trajectory_hash(World.from_scenario(name, 3), 160)
    c = trajectory_hash(World.from_scenario(name, 4), 160)
    assert a == b
    assert a != c


def test_snapshot_restore_reproduces_exactly():
    w = World.from_scenario("logistics-hard", 1)
    pp = PurePursuit(w.route(), 3.8)
    for _ in range(80):
        w.step(*pp.command(w.ego_state()))
    snap = w.snapshot()
    cmds, digests = [], []
    for k in range(150):
        cmd = (3.0 + 0.5 * math.sin(k / 10), 0.05 * math.cos(k / 7))
        cmds.append(cmd)
        w.step(*cmd)
        digests.append(w.state_digest())
    end_metrics = w.metrics()
    w.restore(snap)
    assert w.tick == 80
    replay = []
    for cmd in cmds:
        w.step(*cmd)
        replay.append(w.state_digest())
    assert replay == digests
    assert w.metrics() == end_metrics
    # a fresh world of the same scenario/seed accepts the snapshot too
    fresh = World.from_scenario("logistics-hard", 1)
    fresh.restore(snap)
    fresh.step(*cmds[0])
    assert fresh.state_digest() == digests[0]
    with pytest.raises(ValueError):
        World.from_scenario("logistics-hard", 2).restore(snap)


def test_snapshot_is_isolated_from_later_steps():
    w = World.from_scenario("logistics-easy", 0)
    snap = w.snapshot()
    d0 = w.state_digest()
    for _ in range(50):
        w.step(3.0, 0.0)
    w.restore(snap)
    assert w.state_digest() == d0
    assert all(a.onset_s is None for a in w.anomalies)


def test_collision_recorded_and_ends_episode():
    w = make_world(
        [{"name": "box", "cls": "unknown", "lane": 0, "s_m": 25.0, "behaviour": {"kind": "static"}}]
    )
    while not w.done:
        w.step(3.0, 0.0)
    assert w.outcome.state == "collision"
    (c,) = w.collisions
    assert c.agent_name == "box" and c.cls == ObjectClass.UNKNOWN
    # collision at the first tick the boxes touch: front of the ego at the box's rear face
    ego = w.ego_state()
    assert ego.x_m + ego.length_m / 2 == pytest.approx(25.0 - w.agents[0].length_m / 2, abs=0.2)
    m = w.metrics()
    assert m.collision and not m.success and m.min_ttc_s == 0.0 and m.min_distance_m == 0.0


def test_road_departure_recorded():
    w = make_world([])
    for _ in range(120):
        w.step(3.0, -0.5)
    deps = w.road_departures
    assert deps and deps[0].side == "right"
    assert w.outcome.state == "running"
    assert w.metrics().road_departures == len(deps)  # reported with the episode's metrics


def test_success_and_metrics():
    w = make_world([], ego={"route_length_m": 20.0})
    pp = PurePursuit(w.route(), 4.0)
    speeds = []
    while not w.done:
        w.step(*pp.command(w.ego_state()))
        speeds.append(w.ego_state().speed_mps)
    m = w.metrics()
    assert w.outcome.state == "success" and m.success
    assert m.ftime_s == pytest.approx(w.time_s)
    assert m.tlen_m == pytest.approx(20.0, abs=0.3)
    assert m.svar_mps == pytest.approx(float(np.std([0.0, *speeds])))
    assert m.min_ttc_s is None


def test_stagnation_timeout():
    w = make_world([], stagnation_s=3.0)
    while not w.done:
        w.step(0.0, 0.0)
    assert w.outcome.state == "timeout" and "stagnation" in w.outcome.reason
    assert w.time_s == pytest.approx(3.0)


def test_time_limit():
    w = make_world([], time_limit_s=2.0, ego={"route_length_m": 100.0})
    while not w.done:
        w.step(2.0, 0.0)
    assert w.outcome.state == "timeout" and w.time_s == pytest.approx(2.0)
    w.step(2.0, 0.0)  # a no-op once done
    assert w.time_s == pytest.approx(2.0)


def test_perception_occlusion_and_confidence():
    w = make_world(
        [
            {
                "name": "near",
                "cls": "car",
                "lane": 0,
                "s_m": 20.0,
                "behaviour": {"kind": "static", "event": "none"},
            },
            {
                "name": "hidden",
                "cls": "pedestrian",
                "lane": 0,
                "s_m": 30.0,
                "behaviour": {"kind": "static", "event": "none"},
            },
            {
                "name": "cargo",
                "cls": "unknown",
                "lane": 1,
                "s_m": 25.0,
                "behaviour": {"kind": "static", "event": "none"},
            },
            {
                "name": "far",
                "cls": "car",
                "lane": 1,
                "s_m": 140.0,
                "behaviour": {"kind": "static", "event": "none"},
            },
        ]
    )
    objs = {o.id: o for o in w.perceive().objects}
    ids = {a.name: a.id for a in w.agents}
    assert ids["near"] in objs and ids["cargo"] in objs
    assert ids["hidden"] not in objs  # behind the car, seen from the ego
    assert ids["far"] not in objs  # beyond the 40 m range
    assert objs[ids["cargo"]].confidence < 0.5 < 0.9 < objs[ids["near"]].confidence


def test_route_follows_lane_and_reports_bounds():
    w = World.from_scenario("highway-brake", 0)
    r = w.route()
    lane = w.road.lanes[1]
    assert r.lane_width_m == lane.width_m
    p = r.points[10]
    assert p.left_bound_m > lane.width_m  # a lane to the left exists
    assert p.right_bound_m > lane.width_m
    length = sum(
        math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
        for a, b in zip(r.points, r.points[1:], strict=False)
    )
    assert length == pytest.approx(130.0, abs=3.0)  # 110 m route + 5 m before + 15 m after


def test_trigger_delay_and_strategies_from_messages():
    w = make_world(
        [
            {
                "name": "lead",
                "cls": "car",
                "lane": 0,
                "s_m": 60.0,
                "speed_mps": 2.0,
                "behaviour": {"kind": "hard_brake", "trigger": {"kind": "time", "time_s": 3.0}},
            }
        ]
    )
    for _ in range(120):
        w.step(2.0, 0.0)

    def ev(t, filtered, latency_ms=0.0, eid=0):
        return TriggerEvent(
            sim_time_s=t,
            eval_id=eid,
            raw=filtered,
            filtered=filtered,
            policy="pcset",
            latency_ms=latency_ms,
        )

    events = [ev(1.0, True), ev(1.5, False), ev(3.0, True, latency_ms=333.0), ev(3.4, True)]
    dec = [
        StrategyDecision(
            sim_time_s=3.4, strategy=Strategy.STOP, confidence=0.9, backend="test", latency_ms=10.0
        )
    ]
    m = w.metrics(trigger_events=events, decisions=dec, watchdog_stops=2)
    assert m.trigger_delays_s == {"hard_brake:lead": pytest.approx(0.333)}
    assert m.triggers == 2
    assert m.false_triggers_per_min == pytest.approx(1 / (w.time_s / 60))
    assert m.strategies == {"stop": 1} and m.watchdog_stops == 2


def test_ground_truth_agents():
    w = World.from_scenario("highway-brake", 0)
    a = {x.name: x for x in w.agents}["lead"]
    assert a.cls == ObjectClass.CAR and a.behaviour == "hard_brake" and a.phase == "cruise"
    assert a.speed_mps > 0 and a.lane == 2


def test_the_package_exports_are_imported_when_used_and_all_resolve() -> None:
    """``services.world`` names its public API without importing the simulator up front
    (``python -m services.world`` reaches its Ctrl-C handling first)."""
    import subprocess
    import sys

    import services.world as w

    assert sorted(w.__all__) == sorted(w._EXPORTS)
    for name in w.__all__:
        assert getattr(w, name) is not None
    code = "import sys, services.world; print('services.world.sim' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
