"""The whole stack over Zenoh: every method closes the loop; faults do not crash it.

Real processes (trigger, strategy, controller, world) on the test router; the test process is
the passive recorder. Episodes are short (a few seconds of sim time).
"""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path

import pytest

from eamp.experiments.episode import deterministic_metrics
from eamp.experiments.methods import get_method
from tests.experiments.helpers import episode

# the student shipped until 2026-12-24 (weights 98c7874d9b7b4177): a scenario's driver below
STUDENT_4050 = Path(__file__).resolve().parents[1] / "data" / "compact_student_4050.pt"

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def _complete(res, trace) -> None:
    """Every tick up to the end had an ego state and a command."""
    assert res.state in ("success", "timeout", "collision"), res.reason
    assert set(range(res.ticks)) <= set(trace.commands), "a tick without a command"
    assert set(range(res.ticks)) <= set(trace.egos)
    # what the world counted is what the commands said
    assert res.metrics.lockstep_gaps == sum(bool(c.lockstep_gaps) for c in trace.commands.values())


async def test_every_method_runs_the_closed_loop(make_stack) -> None:
    st = make_stack("rda")
    seen, runs = {}, []
    # pcs: tests/experiments/test_run_cli.py; the last EAMP run streams the camera (the stack
    # asks for frames on request otherwise): the same frames, so the same episode
    for i, name in enumerate(("eamp", "rda", "ocp", "eamp")):
        restarted = st.set_method(get_method(name))
        assert set(restarted) <= {"trigger"}  # only the trigger's settings differ
        env = {"EAMP_WORLD_CAMERA": "stream"} if i == 3 else None
        # EAMP on the easy level's jaywalker: the gate fires and the student answers
        where = ("logistics-easy", 2, 8.0) if name == "eamp" else ("highway-brake", 1, 3.0)
        res, trace = await episode(st, where[0], where[1], time_limit_s=where[2], world_env=env)
        _complete(res, trace)
        assert res.state == "timeout" and res.metrics.watchdog_stops == 0
        assert res.metrics.road_departures == 0  # the controller kept the robot on the road
        assert res.metrics.lockstep_gaps == 0  # exact lockstep: every wait was met
        assert trace.triggers, "the trigger evaluated"
        seen[name] = {e.policy for e in trace.triggers}
        assert res.metrics.tlen_m > 1.0  # the robot drove
        runs.append((res, trace))
    assert seen == {"rda": {"none"}, "ocp": {"confidence"}, "eamp": {"pcset"}}
    # the long-lived services reset per episode, and the camera mode changes nothing: EAMP
    # again gives the same episode
    assert {t.camera for t in runs[0][1].ticks.values()} == {"query"}
    assert {t.camera for t in runs[1][1].ticks.values()} == {"off"}  # RDA: nobody reads one
    assert {t.camera for t in runs[-1][1].ticks.values()} == {"stream"}
    (a, ta), (b, tb) = runs[0], runs[-1]
    assert deterministic_metrics(a.summary()) == deterministic_metrics(b.summary())
    assert [ta.egos[k] for k in sorted(ta.egos)] == [tb.egos[k] for k in sorted(tb.egos)]
    # the gate's answers (with its probability in the description) and the decisions: the
    # frames it and the student saw were the same
    assert any(e.raw for e in ta.triggers) and ta.decisions, "nothing to compare"
    assert [(e.raw, e.description) for e in ta.triggers] == [
        (e.raw, e.description) for e in tb.triggers
    ]
    assert [(d.strategy, d.confidence) for d in ta.decisions] == [
        (d.strategy, d.confidence) for d in tb.decisions
    ]


async def test_a_serving_world_runs_the_episode_a_world_process_runs(make_stack) -> None:
    """The bench's world serves episode after episode (EAMP_WORLD_SERVE): EAMP on the easy
    level's jaywalker, another scenario in between, the jaywalker again, all in one world
    process, give the episode a world process of its own gives."""
    st = make_stack("eamp", world_server=True)
    runs = []
    for where in (
        ("logistics-easy", 2, 8.0),
        ("highway-brake", 1, 3.0),
        ("logistics-easy", 2, 8.0),
    ):
        res, trace = await episode(st, where[0], where[1], time_limit_s=where[2])
        _complete(res, trace)
        assert res.state == "timeout" and res.metrics.watchdog_stops == 0
        assert res.metrics.lockstep_gaps == 0
        runs.append((res, trace, st.procs["world"].pid))
    assert len({pid for *_, pid in runs}) == 1, "one world process served every episode"
    st.stop_service("world")
    st.world_server = False  # the same stack, now with a world process per episode
    runs.append((*await episode(st, "logistics-easy", 2, time_limit_s=8.0), None))
    assert "world" not in st.procs and st.world is not None
    a, ta, _ = runs[0]
    assert a.scenario == "logistics-easy" and ta.decisions, "nothing to compare"
    for res, trace, _ in (runs[2], runs[3]):
        assert deterministic_metrics(res.summary()) == deterministic_metrics(a.summary())
        assert [trace.egos[k] for k in sorted(trace.egos)] == [ta.egos[k] for k in sorted(ta.egos)]
        assert [(d.strategy, d.confidence) for d in trace.decisions] == [
            (d.strategy, d.confidence) for d in ta.decisions
        ]


async def test_killing_the_strategy_keeps_the_last_strategy_and_the_episode_ends(
    make_stack,
) -> None:
    st = make_stack("pcs")  # PCS: a trigger pulse at t=0, a decision effective at ~2 s
    killed: dict = {}

    def during(trace) -> None:
        if not killed and trace.decisions:
            st.kill_service("strategy")
            d = trace.decisions[-1]
            killed.update(tick=max(trace.commands, default=0), decision=d)

    res, trace = await episode(st, "logistics-easy", 2, time_limit_s=8.0, during=during)
    assert killed, "no decision was made before the time limit"
    _complete(res, trace)
    assert res.metrics.watchdog_stops == 0  # the controller never stalled the world
    # not exact lockstep from the kill on, and the episode says so
    cmds = sorted(trace.commands.items())
    assert not any(c.lockstep_gaps for k, c in cmds if k <= killed["tick"])
    assert "ack:strategy" in cmds[-1][1].lockstep_gaps
    assert res.metrics.lockstep_gaps > 0 and "lockstep gaps=" in res.reason
    d = killed["decision"]
    effective_s = d.sim_time_s + d.latency_ms / 1000.0
    after = [c for k, c in sorted(trace.commands.items()) if k > killed["tick"]]
    assert after and after[-1].tick == res.ticks - 1
    # the controller stays on the decided strategy for its hold (3 s) although the strategy
    # process is gone; PCS pulses again (t ~ 5.25 s) but the dead service never answers
    held = [c for c in after if effective_s + 0.05 <= c.sim_time_s <= effective_s + 2.9]
    assert held and all(c.active_strategy == d.strategy for c in held)
    assert len(trace.decisions) == 1
    assert len({e.eval_id for e in trace.triggers if e.filtered}) >= 2  # the second pulse


async def test_killing_the_controller_makes_the_watchdog_stop_the_robot(make_stack) -> None:
    st = make_stack("rda")
    killed: dict = {}

    def during(trace) -> None:
        # early (1 s in, of 6 s): the runner sees commands some ticks late (once about 50),
        # and the kill must leave the world ticks to miss the controller in
        if not killed and len(trace.commands) >= 20:
            st.kill_service("controller")
            killed["seen"] = max(trace.commands)

    res, trace = await episode(
        st,
        "logistics-easy",
        0,
        time_limit_s=6.0,
        during=during,  # the default command timeout (60 s): the world sees the token go
    )
    assert killed
    assert res.state == "timeout" and not res.metrics.collision
    # the controller's last command: the runner had seen up to killed["seen"] at the kill,
    # and the ones it sent before dying but the runner had not yet received came after
    last = max(trace.commands)
    assert killed["seen"] <= last < res.ticks - 1  # nothing commanded after the kill
    # every tick up to its death commanded, every one after it braked by the watchdog
    assert sorted(trace.commands) == list(range(last + 1))
    assert res.metrics.watchdog_stops == res.ticks - (last + 1)
    speeds = [e.speed_mps for k, e in sorted(trace.egos.items()) if k > last]
    assert speeds[0] > 0.5  # it was moving when the controller died
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(speeds))
    assert speeds[-1] == pytest.approx(0.0, abs=1e-6)  # and the watchdog stopped it


async def test_fixed_latencies_of_the_profile_are_the_ones_the_episode_records(make_stack):
    st = make_stack("eamp", latency_profile="Paper, student=250ms, trigger=50")
    res, trace = await episode(st, "logistics-easy", 2, time_limit_s=8.0)
    assert res.latency_profile == "paper,trigger=50,student=250"  # recorded in one spelling
    assert trace.triggers and trace.decisions, "nothing to check"
    assert {e.latency_ms for e in trace.triggers} == {50.0}
    assert {d.latency_ms for d in trace.decisions} == {250.0}


async def test_realtime_mode_closes_the_loop_on_the_wall_clock(make_stack) -> None:
    st = make_stack("rda", latency_profile="measured")
    res, trace = await episode(st, "logistics-easy", 0, mode="realtime", time_limit_s=4.0)
    assert res.state == "timeout" and res.mode == "realtime" and trace.commands
    # each tick drove on the newest command or, none being fresh, was braked: how many of
    # which depends on how fast the machine answers, not on the protocol
    ok, braked = map(int, re.search(r"commands ok=(\d+) .* watchdog=(\d+)", res.reason).groups())
    assert braked == res.metrics.watchdog_stops and ok + braked == res.ticks
    assert ok > 0 and res.metrics.tlen_m > 0.0  # the loop closed: a command drove the robot


@pytest.mark.slow
async def test_a_turned_robot_backs_off_in_line_with_the_road_and_gets_through(make_stack) -> None:
    """keyframes seed 5006, outside the shipped seeds: a nudge leaves EAMP stopped close
    behind a small cargo, turned 0.25 rad towards the road's edge, and its overtake plan
    stays at a standstill. The cargo's box is 2.1 m across the robot's heading, out of its
    lane, but the SMPC's keep-out around it reaches the robot's path, so it backs off, and
    backing off while steering in line with the road lets it pass. Backing off straight
    leaves it turned, and it reaches the goal too late; counting boxes only, or without the
    back-off, the stagnation rule ends it.

    The student that drives it there is the one shipped until 2026-12-24 (4050 samples,
    kept in tests/data for this): the shipped one answers otherwise on this seed and never
    gets stuck, and the state is what the test is about, not the student."""
    old = {"EAMP_STRATEGY_CHECKPOINT_PATH": str(STUDENT_4050)}
    res, trace = await episode(make_stack("eamp", env=old), "keyframes", 5006)
    _complete(res, trace)
    backing = [c for _, c in sorted(trace.commands.items()) if c.fallback == "back_off"]
    assert res.state == "success" and backing, res.reason
    assert all(c.speed_mps < 0.0 for c in backing)
    start, end = trace.egos[backing[0].tick], trace.egos[backing[-1].tick + 1]
    assert abs(end.yaw_rad) < 0.5 * abs(start.yaw_rad)  # (the road runs along +x there)
    assert math.hypot(end.x_m - start.x_m, end.y_m - start.y_m) > 1.0
    assert min(e.speed_mps for e in trace.egos.values()) < 0.0
    assert res.metrics.fallbacks.get("back_off") == len(backing)  # the world counted each tick
    straight = make_stack("eamp", env={**old, "EAMP_CONTROLLER_BACKOFF__HEADING_GAIN_PER_S": "0"})
    res_straight, trace_straight = await episode(straight, "keyframes", 5006)
    assert res_straight.reason.startswith("time limit"), res_straight.reason
    backing = [c for c in trace_straight.commands.values() if c.fallback == "back_off"]
    assert backing and all(c.steer_rad == 0.0 for c in backing)
    for env in (
        {"EAMP_CONTROLLER_BACKOFF__AHEAD": "boxes"},
        {"EAMP_CONTROLLER_BACKOFF__ENABLED": "false"},
    ):
        res_off, trace_off = await episode(
            make_stack("eamp", env={**old, **env}), "keyframes", 5006
        )
        assert res_off.reason.startswith("stagnation"), (env, res_off.reason)
        assert not any(c.fallback == "back_off" for c in trace_off.commands.values())
        assert "back_off" not in res_off.metrics.fallbacks
