"""docs/replace-a-service.md: the outside controller of the docs drives the real world, and
the outside world of the docs runs an episode with the real trigger, strategy and controller."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from eamp.experiments.stack import spawn
from eamp.launch import stop_all
from services.world import metrics as mx
from shared.bus import Bus
from shared.messages import ControlCommand, EpisodeStatus, StrategyDecision, TriggerEvent
from shared.settings import ZenohSettings
from tests.support.waiting import until

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "replace-a-service.md"
EXAMPLE = ROOT / "eamp" / "experiments" / "example_controller.py"
WORLD = ROOT / "eamp" / "experiments" / "example_world.py"


@pytest.mark.parametrize("example", [EXAMPLE, WORLD], ids=lambda p: p.stem)
def test_the_doc_shows_the_tested_example_verbatim(example: Path) -> None:
    doc = DOC.read_text()
    marker = doc.index(f"<!-- example: {example.relative_to(ROOT)} ")
    start = doc.index("```python\n", marker) + len("```python\n")
    block = doc[start : doc.index("```\n", start)]
    assert block == example.read_text()


@pytest.mark.timeout(180)
async def test_an_outside_controller_replaces_the_controller_service(
    zenoh_env: dict[str, str], bus: Bus, tmp_path: Path
) -> None:
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    cmds = bus.subscribe(bus.keys.command, ControlCommand, "queue", 1 << 16)
    env = {**zenoh_env, "EAMP_WORLD_WAIT_FOR": "controller"}
    procs = {
        "mine": spawn([sys.executable, str(EXAMPLE)], env, tmp_path / "mine.log"),
        "world": spawn(
            [
                sys.executable,
                "-m",
                "services.world",
                "--scenario",
                "logistics-easy",
                "--seed",
                "4",
                "--time-limit-s",
                "6",
            ],
            env,
            tmp_path / "world.log",
        ),
    }
    try:
        final = None
        while final is None:
            s = await status.get(timeout_s=150)
            final = s if s.state != "running" else None
    finally:
        stop_all(procs)
    m = final.metrics
    assert final.state == "timeout" and not m.collision  # 6 s of driving, no crash
    assert m.watchdog_stops == 0  # a command arrived for every tick
    assert m.tlen_m > 10.0  # it follows the route forward
    # one command per tick (the last ones may still be in flight to this listener)
    await until(lambda: cmds.received >= final.tick, "a command per tick received")
    assert cmds.received == final.tick
    assert "road departures=0" in final.reason


@pytest.mark.slow
@pytest.mark.timeout(240)
async def test_an_outside_world_runs_an_episode_with_the_real_services(
    make_stack, tmp_path: Path
) -> None:
    """The world of the docs (its own road, car and kinematics; no services.world.World)
    against EAMP's trigger, strategy and controller in lockstep: the robot passes the braking
    car to the goal, every tick has its command, and the metrics it publishes are those of
    what it heard on the bus."""
    stack = make_stack("eamp")
    zs = ZenohSettings(mode="client", connect=[stack.endpoint], namespace=stack.namespace)
    async with Bus(zs, service="test-runner") as bus:
        status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
        cmds = bus.subscribe(bus.keys.command, ControlCommand, "queue", 1 << 16)
        heard: list[TriggerEvent] = []
        picks: list[StrategyDecision] = []
        bus.subscribe(bus.keys.trigger, TriggerEvent, callback=heard.append)
        bus.subscribe(bus.keys.decision, StrategyDecision, callback=picks.append)
        world = spawn([sys.executable, str(WORLD)], stack.env("world"), tmp_path / "world.log")
        try:
            first = await status.get(timeout_s=180)  # once the three services are up
            final = await status.get(timeout_s=180)
            await until(lambda: world.poll() is not None, "the world exits after its episode")
        finally:
            stop_all({"world": world})
        assert world.returncode == 0, (tmp_path / "world.log").read_text()[-2000:]
        assert (first.state, first.tick) == ("running", 0)
        m = final.metrics
        assert final.state == "success" and m.success and not m.collision, final.reason
        assert final.ego is not None and final.ego.x_m >= 60.0 and final.ego.tick == final.tick
        assert m.watchdog_stops == 0 and m.lockstep_gaps == 0  # every tick had its command
        assert m.road_departures == 0 and m.min_ttc_s is not None  # it came near the car
        await until(lambda: cmds.received >= final.tick, "a command per tick received")
        assert cmds.received == final.tick

        # what the world counted is what the trigger and the strategy said on the bus (all of
        # it reached the world before its last tick; this listener may still be behind)
        def counted() -> bool:
            samples = [
                mx.TriggerSample(e.sim_time_s + e.latency_ms / 1e3, e.filtered) for e in heard
            ]
            strategies = mx.strategy_counts(d.strategy.value for d in picks)
            return m.triggers == len(mx.rising_edges(samples)) and m.strategies == strategies

        await until(counted, "the metrics count the events and decisions heard")
        assert heard and {e.policy for e in heard} == {"pcset"}  # the real trigger took part
        assert set(m.trigger_delays_s) == {"hard_brake:lead"}  # the example's one anomaly
