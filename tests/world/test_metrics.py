"""Metrics and box geometry: collision and TTC cases with analytic answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.world import metrics as mx
from services.world.geometry import box_corners, box_distance, boxes_overlap


def box(x, y, yaw=0.0, L=4.0, W=2.0, vx=0.0, vy=0.0):
    return mx.Box(x, y, yaw, L, W, vx, vy)


def test_overlap_axis_aligned_and_rotated():
    a = box_corners(0, 0, 0, 4, 2)
    assert boxes_overlap(a, box_corners(3.9, 0, 0, 4, 2))
    assert not boxes_overlap(a, box_corners(4.1, 0, 0, 4, 2))
    # a 45-degree box whose corner pokes in at x ~ 2 + tiny
    r = 0.5 * math.sqrt(2)
    assert boxes_overlap(a, box_corners(2.0 + r - 0.05, 0, math.pi / 4, 1, 1))
    assert not boxes_overlap(a, box_corners(2.0 + r + 0.05, 0, math.pi / 4, 1, 1))
    # diagonal neighbours: AABBs would overlap, the SAT must not
    assert not boxes_overlap(
        box_corners(0, 0, math.pi / 4, 2, 2), box_corners(1.6, 1.6, 0, 0.8, 0.8)
    )


def test_box_distance():
    a = box_corners(0, 0, 0, 4, 2)
    assert box_distance(a, box_corners(7, 0, 0, 4, 2)) == pytest.approx(3.0)
    assert box_distance(a, box_corners(2, 0, 0, 4, 2)) == 0.0


def test_ttc_head_on():
    ego = box(0, 0, vx=5.0)
    other = box(30, 0, yaw=math.pi, vx=-5.0)
    # gap 30 - 4 = 26 m closing at 10 m/s -> 2.6 s
    assert mx.ttc_constant_velocity(ego, [other]) == pytest.approx(2.6)


def test_ttc_following():
    ego = box(0, 0, vx=5.0)
    lead = box(12, 0, vx=3.0)
    assert mx.ttc_constant_velocity(ego, [lead]) == pytest.approx((12 - 4) / 2.0)


def test_ttc_crossing():
    ego = box(0, 0, L=2.0, W=1.0, vx=2.0)
    # a pedestrian 0.5 x 0.5 crossing from the right 6 m ahead, 3 m to the side, 1.5 m/s
    ped = box(6.0, -3.0, yaw=math.pi / 2, L=0.5, W=0.5, vy=1.5)
    # ego front reaches x = 5.75 at t = (5.75 - 1) / 2 = 2.375 and leaves x = 6.25 at 3.625;
    # pedestrian enters y in [-0.75, 0.75] at t = (3 - 0.75) / 1.5 = 1.5, leaves at 2.5
    assert mx.ttc_constant_velocity(ego, [ped]) == pytest.approx(2.375)
    late = box(6.0, -6.0, yaw=math.pi / 2, L=0.5, W=0.5, vy=1.5)  # arrives after the ego passed
    # pedestrian in the lane band from t = 3.5 to 4.5 while the ego is there 2.375..3.625
    assert mx.ttc_constant_velocity(ego, [late]) == pytest.approx(3.5)
    never = box(6.0, -12.0, yaw=math.pi / 2, L=0.5, W=0.5, vy=1.5)
    assert mx.ttc_constant_velocity(ego, [never]) is None


def test_ttc_parallel_miss_and_horizon():
    ego = box(0, 0, vx=5.0)
    beside = box(10, 3.5, vx=-5.0)  # next lane, passes without touching
    assert mx.ttc_constant_velocity(ego, [beside]) is None
    far = box(100, 0, vx=0.0)
    assert mx.ttc_constant_velocity(ego, [far]) is None  # beyond the 5 s horizon
    assert mx.ttc_constant_velocity(ego, [far], horizon_s=30.0) == pytest.approx(96 / 5)


def test_ttc_ignores_traffic_from_behind_but_counts_overlap():
    ego = box(0, 0, vx=2.0)
    behind = box(-10, 0, vx=6.0)
    assert mx.ttc_constant_velocity(ego, [behind]) is None
    assert mx.ttc_constant_velocity(ego, [behind], front_only=False) == pytest.approx(6 / 4)
    assert mx.ttc_constant_velocity(ego, [box(-1, 0)]) == 0.0


def test_ttc_of_a_reversing_ego_looks_behind_it():
    """Backing up at 1 m/s towards a box 6 m behind (centre to centre): the gap of 2 m
    closes in 2 s; a box ahead, which it moves away from, no longer counts."""
    ego = box(0, 0, vx=-1.0)
    assert mx.reversing(ego) and not mx.reversing(box(0, 0, vx=1.0))
    assert not mx.reversing(box(0, 0))  # standing: forward, as before
    assert mx.ttc_constant_velocity(ego, [box(-6, 0)]) == pytest.approx(2.0)
    oncoming = box(6, 0, vx=-3.0)  # closes on it from ahead faster than it backs away
    assert mx.ttc_constant_velocity(ego, [oncoming]) is None
    assert mx.ttc_constant_velocity(ego, [oncoming], front_only=False) == pytest.approx(1.0)
    facing_west = box(0, 0, yaw=math.pi, vx=1.0)  # heading -x, moving +x: reversing too
    assert mx.reversing(facing_west)
    assert mx.ttc_constant_velocity(facing_west, [box(6, 0)]) == pytest.approx(2.0)


def test_pair_geometry_clearance():
    clearance, ttc = mx.pair_geometry(box(0, 0), np.array([[10, 0, 0, 4, 2, 0, 0]]))
    assert clearance[0] == pytest.approx(6.0)
    assert math.isinf(ttc[0])


def test_min_ttc_speed_std_path_length():
    assert mx.min_ttc([None, 3.0, 1.5, None]) == 1.5
    assert mx.min_ttc([None, None]) is None
    assert mx.speed_std([1.0, 3.0]) == pytest.approx(1.0)  # population std
    assert mx.speed_std([2.0, 2.0, -1.0, -1.0]) == pytest.approx(0.5)  # of the speed, |v|
    assert mx.speed_std([]) == 0.0
    assert mx.path_length([0, 3, 3], [0, 4, 0]) == pytest.approx(9.0)


def sample(t, f, latency=0.0):
    return mx.TriggerSample(t + latency, f)


def test_rising_edges_and_trigger_delay():
    samples = [
        sample(1, False),
        sample(2, True),
        sample(3, True),
        sample(4, False),
        sample(10.5, True),
    ]
    assert mx.rising_edges(samples) == [2, 10.5]
    onsets = [
        mx.Onset("jaywalk:p", 10.0, 12.0),
        mx.Onset("cut_in:b", 30.0, 31.0),
        mx.Onset("hard_brake:l", None, None),
    ]
    delays = mx.trigger_delays(onsets, samples, episode_end_s=40.0)
    assert delays == {"jaywalk:p": pytest.approx(0.5), "cut_in:b": None}
    # the first filtered evaluation after the onset counts, even if the bit was already high
    held = [sample(9.0, True), sample(9.5, True), sample(10.2, True)]
    assert mx.trigger_delays(onsets[:1], held, 40.0) == {"jaywalk:p": pytest.approx(0.2)}
    # evaluations after the window (end + 2 s grace) do not count
    late = [sample(14.5, True)]
    assert mx.trigger_delays(onsets[:1], late, 40.0) == {"jaywalk:p": None}


def test_false_triggers_per_minute():
    samples = [
        sample(2, True),
        sample(3, False),
        sample(10.5, True),
        sample(11, False),
        sample(50, True),
    ]
    onsets = [mx.Onset("jaywalk:p", 10.0, 12.0)]
    # edges at 2 (false), 10.5 (true), 50 (false) over 60 s -> 2 per minute
    assert mx.false_triggers_per_min(onsets, samples, 60.0) == pytest.approx(2.0)
    # an anomaly that never ended covers the rest of the episode (+ grace)
    assert mx.false_triggers_per_min([mx.Onset("x", 40.0, None)], samples, 60.0) == pytest.approx(
        2.0
    )


def test_strategy_counts():
    assert mx.strategy_counts(["stop", "yield", "stop"]) == {"stop": 2, "yield": 1}


@pytest.mark.parametrize(
    ("scenario", "seed"), [("highway-brake", 0), ("logistics-hard", 0), ("logistics-medium", 3)]
)
def test_the_recorder_of_a_world_of_ones_own_measures_as_the_world_does(
    scenario: str, seed: int
) -> None:
    """A bridge that records its episode with EpisodeRecorder (docs/replace-a-service.md,
    section 4) gets the metrics World computes from its own state: a braking lead car,
    jaywalkers and cut-ins, a collision, commands with gaps and a fallback, a watchdog stop,
    trigger events and a decision."""
    from services.world import World
    from services.world.autopilot import CautiousPursuit
    from services.world.metrics import EpisodeRecorder, Onset
    from shared.messages import ControlCommand, StrategyDecision, TriggerEvent

    world = World.from_scenario(scenario, seed)
    driver = CautiousPursuit(world.route())
    rec = EpisodeRecorder()
    rec.tick(world.ego_state(), world.agent_array())
    events, decisions = [], []
    while not world.done and world.tick < 300:
        ego = world.ego_state()
        speed, steer = driver.command_with_objects(ego, world.perceive())
        cmd = ControlCommand(
            sim_time_s=ego.sim_time_s, tick=ego.tick, speed_mps=speed, steer_rad=steer
        )
        if ego.tick % 40 == 7:  # some of the ticks that a controller solves inexactly
            cmd = cmd.model_copy(update={"lockstep_gaps": [f"trigger:{ego.tick}/9"]})
        if ego.tick % 50 == 3:
            cmd = cmd.model_copy(update={"fallback": "shifted_plan"})
        rec.command(None if ego.tick == 11 else cmd)  # tick 11: the watchdog braked
        world.step(0.0 if ego.tick == 11 else speed, steer)
        rec.tick(world.ego_state(), world.agent_array())
        if ego.tick % 7 == 0:  # a trigger evaluation, on from 4 s
            on = ego.sim_time_s >= 4.0
            events.append(
                TriggerEvent(
                    sim_time_s=ego.sim_time_s,
                    eval_id=len(events),
                    raw=on,
                    filtered=on,
                    policy="pcset",
                    latency_ms=333.0,
                )
            )
        if ego.tick == 100:
            decisions.append(
                StrategyDecision(
                    sim_time_s=ego.sim_time_s,
                    strategy="follow",
                    confidence=0.9,
                    backend="b",
                    latency_ms=1.0,
                )
            )
    gaps = sum(1 for k in range(world.tick) if k % 40 == 7 and k != 11)
    fallbacks = {"shifted_plan": sum(1 for k in range(world.tick) if k % 50 == 3 and k != 11)}
    ours = world.metrics(events, decisions, 1, gaps, fallbacks, {"trigger:#/#": gaps})
    onsets = [Onset(a.key, a.onset_s, a.end_s) for a in world.anomalies]
    end = world.outcome.state if world.done else "timeout"
    theirs = rec.metrics(end, world.time_s, events, decisions, onsets, len(world.road_departures))
    assert world.anomalies and ours.min_ttc_s is not None  # something to measure
    if not world.done:  # stopped here, not by the world: only the outcome differs
        ours = ours.model_copy(update={"timeout": True})
    assert theirs == ours
