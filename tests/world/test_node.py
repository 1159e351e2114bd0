"""The world node over real Zenoh: this test plays the controller in lockstep."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys

import msgpack
import pytest

from services.world.node import REPEAT_FINAL_S, WorldNode
from services.world.settings import WorldSettings
from shared.bus import Bus, QueryError
from shared.messages import (
    CameraFrame,
    CameraFrames,
    CameraRequest,
    ControlCommand,
    EgoState,
    EpisodeStatus,
    ObjectList,
    Route,
    Strategy,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)
from tests.support.waiting import WAIT_S, announced, until


def cmd(tick: int, speed: float = 3.0, steer: float = 0.0) -> ControlCommand:
    return ControlCommand(sim_time_s=tick * 0.05, tick=tick, speed_mps=speed, steer_rad=steer)


async def final_status(sub, timeout_s: float = 10.0) -> EpisodeStatus:
    while True:
        st = await sub.get(timeout_s)
        if st.metrics is not None or st.state == "aborted":
            return st


def _sensor_subscriptions(bus):
    """Queues for what the world publishes every tick: ticks, ego states, objects, frames."""
    k = bus.keys
    return (
        bus.subscribe(k.tick, WorldTick, "queue"),
        bus.subscribe(k.ego, EgoState, "queue"),
        bus.subscribe(k.objects, ObjectList, "queue"),
        bus.subscribe(k.camera, CameraFrame, "queue"),
    )


async def test_lockstep_waits_counts_and_runs_the_watchdog(zenoh_settings, bus):
    settings = WorldSettings(
        scenario="logistics-easy",
        seed=0,
        wait_for=["controller"],
        start_timeout_s=20.0,
        command_timeout_s=30.0,
        episode_time_limit_s=0.6,
        linger_s=0.0,
        zenoh=zenoh_settings,
    )
    k = bus.keys
    ticks, egos, objs, cams = _sensor_subscriptions(bus)
    routes = bus.subscribe(k.route, Route, "queue")
    status = bus.subscribe(k.episode, EpisodeStatus, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        node = WorldNode(settings, wbus)
        stop = asyncio.Event()
        task = asyncio.create_task(node.run(stop))
        # the world waits for the controller's liveliness token before tick 0
        with pytest.raises(TimeoutError):
            await ticks.get(0.6)
        bus.declare_alive("controller")
        t0 = await ticks.get(10.0)
        assert t0.tick == 0 and t0.mode == "lockstep" and t0.dt_s == 0.05
        assert (await routes.get(2.0)).points
        assert (await egos.get(2.0)).tick == 0
        assert (await objs.get(2.0)).tick == 0
        frame = await cams.get(2.0)
        assert frame.tick == 0 and frame.encoding == "jpeg" and frame.width == 320
        # malformed (undecodable, non-finite) and stale commands are ignored: no step
        bus.put_raw(k.command, b"\x00not msgpack")
        bus.publish(k.command, cmd(0).model_copy(update={"episode_id": "another"}))  # ignored
        bus.publish(k.command, cmd(7))
        nan = msgpack.packb({**cmd(0).model_dump(), "speed_mps": float("nan")}, use_bin_type=True)
        bus.put_raw(k.command, nan)  # (a ControlCommand cannot hold NaN: another sender's)
        await until(
            lambda: node.counters.malformed == 2 and node.counters.stale == 1,
            "the malformed and stale commands counted",
        )
        assert node.counters.foreign == 1  # tick 0's number, but another episode's
        assert node.world.tick == 0 and ticks.pending() == 0  # still waiting for tick 0
        # short, for tick 1's watchdog below, and for tick 1 only: the world reads the
        # timeout before it publishes a tick, so it is set back as tick 1 goes out, on the
        # world's own bus (set when tick 1 arrives here, it would race tick 1's 0.5 s)
        node.settings.command_timeout_s = 0.5
        publish = wbus.publish

        def publish_then_wait_long(key, msg) -> None:
            publish(key, msg)
            if isinstance(msg, WorldTick) and msg.tick == 1:
                node.settings.command_timeout_s = 30.0  # the test answers each tick after it

        wbus.publish = publish_then_wait_long
        bus.publish(k.command, cmd(0, speed=3.0))
        t1 = await ticks.get(5.0)
        assert t1.tick == 1
        ego1 = await egos.get(2.0)
        assert ego1.tick == 1 and ego1.speed_mps > 0
        # no command for tick 1: after the timeout the watchdog brakes and the world goes on
        t2 = await ticks.get(10.0)
        assert t2.tick == 2
        ego2 = await egos.get(2.0)
        assert ego2.speed_mps < ego1.speed_mps
        assert node.counters.watchdog == 1
        assert node.counters.stale == 1
        assert node.counters.malformed == 2
        assert node.settings.command_timeout_s == 30.0  # no more watchdog
        bus.publish(
            k.trigger,
            TriggerEvent(
                sim_time_s=0.05, eval_id=0, raw=True, filtered=True, policy="pcset", latency_ms=0.0
            ),
        )
        bus.publish(
            k.decision,
            StrategyDecision(
                sim_time_s=0.1,
                strategy=Strategy.YIELD,
                confidence=0.8,
                backend="test",
                latency_ms=1.0,
            ),
        )
        tick = t2
        while tick.tick < 12:
            c = cmd(tick.tick)
            if tick.tick in (4, 5):  # solved without all inputs: counted, not refused
                gaps = ["trigger:objects", f"trigger:{tick.tick}/9"]  # (counts are kinds' #)
                c = c.model_copy(update={"lockstep_gaps": gaps})
            if tick.tick in (6, 7, 9):  # a controller fallback drove these: counted by kind
                kind = "back_off" if tick.tick == 9 else "emergency_stop"
                c = c.model_copy(update={"fallback": kind})
            bus.publish(k.command, c)
            try:
                tick = await ticks.get(5.0)
            except TimeoutError:
                break
        final = await final_status(status)
        await asyncio.wait_for(task, 10.0)
    assert final.state == "timeout" and final.tick == 12
    m = final.metrics
    assert m is not None and m.watchdog_stops == 1
    assert m.strategies == {"yield": 1} and m.triggers == 1
    assert "stale=1" in final.reason and "malformed=2" in final.reason
    assert m.lockstep_gaps == 2 and final.reason.endswith("; lockstep gaps=2")
    assert m.lockstep_gap_kinds == {"trigger:#/#": 2, "trigger:objects": 2}
    assert m.fallbacks == {"back_off": 1, "emergency_stop": 2}


async def test_a_controller_whose_token_goes_is_braked_for_at_once(zenoh_settings, bus):
    """With the default 60 s command timeout, a controller that answers slowly (1.5 s) is
    waited for, and one whose session ends is not: the world brakes every tick from then on
    instead of waiting a minute per tick."""
    settings = WorldSettings(
        scenario="logistics-easy",
        seed=0,
        wait_for=["controller"],
        start_timeout_s=20.0,
        episode_time_limit_s=1.0,  # 20 ticks
        linger_s=0.0,
        zenoh=zenoh_settings,
    )
    assert settings.command_timeout_s == 60.0
    ticks = bus.subscribe(bus.keys.tick, WorldTick, "queue")
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        await announced(bus, wbus, "listener")  # what the world publishes reaches this test
        node = WorldNode(settings, wbus)
        task = asyncio.create_task(node.run(asyncio.Event()))
        async with Bus(zenoh_settings, service="controller") as ctl:
            ctl.declare_alive()
            for k in range(5):
                tick = await ticks.get(10.0)
                assert tick.tick == k
                if k == 2:
                    await asyncio.sleep(1.5)  # slow, but alive: no watchdog
                ctl.publish(ctl.keys.command, cmd(k))
            await ticks.get(10.0)  # tick 5 is out; the controller's session ends unanswered
        final = await final_status(status, timeout_s=30.0)
        await asyncio.wait_for(task, 10.0)
    assert final.state == "timeout" and final.tick == 20
    assert node.counters.commands == 5
    assert final.metrics is not None and final.metrics.watchdog_stops == 15


async def test_start_timeout_aborts(zenoh_settings, bus):
    settings = WorldSettings(
        scenario="logistics-easy",
        wait_for=["nobody"],
        start_timeout_s=0.5,
        linger_s=0.0,
        zenoh=zenoh_settings,
    )
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        await announced(bus, wbus, "listener")  # the one status reaches this test
        result = await WorldNode(settings, wbus).run(asyncio.Event())
    assert result.state == "aborted"
    assert (await status.get(5.0)).state == "aborted"


def _realtime(zenoh_settings, **kw) -> WorldSettings:
    """A short realtime highway-brake episode that waits for nobody."""
    return WorldSettings(
        scenario="highway-brake", mode="realtime", wait_for=[], zenoh=zenoh_settings, **kw
    )


async def test_realtime_uses_newest_command(zenoh_settings, bus):
    # 2 s (40 ticks), not less: on a loaded machine this test's replies reach the world some
    # ticks late, and the episode must outlast that for its fallbacks to be counted
    settings = _realtime(zenoh_settings, episode_time_limit_s=2.0, linger_s=0.0)
    ticks = bus.subscribe(bus.keys.tick, WorldTick, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        await announced(bus, wbus, "listener")  # tick 0 reaches this test
        node = WorldNode(settings, wbus)
        task = asyncio.create_task(node.run(asyncio.Event()))
        seen = []
        while not task.done():
            try:
                t = await ticks.get(1.0)
            except TimeoutError:
                continue
            seen.append(t.tick)
            assert t.mode == "realtime"
            if t.tick == 0:  # a late command of the last episode: its tick is no newer
                late = cmd(900, speed=0.0).model_copy(update={"episode_id": "the-last-one"})
                bus.publish(bus.keys.command, late)
            mine = cmd(t.tick, speed=4.0).model_copy(update={"episode_id": t.episode_id})
            if t.tick >= 2:  # a fallback from here on: each tick it drives is counted
                mine = mine.model_copy(update={"fallback": "shifted_plan"})
            bus.publish(bus.keys.command, mine)
        final = await task
    assert final.state == "timeout" and final.tick == 40
    fb = final.metrics.fallbacks
    assert list(fb) == ["shifted_plan"] and 0 < fb["shifted_plan"] <= node.counters.commands
    assert seen == sorted(seen) and seen[0] == 0
    assert node.counters.commands > 0 and node.counters.foreign == 1
    assert node.counters.stale == 0  # the late one did not make this episode's stale
    # driven by this episode's commands (4 m/s), not the late one's 0: it moved. (Not its
    # speed at the end: the last ticks are braked if the replies come late on a busy machine.)
    assert final.metrics.tlen_m > 0.0


async def test_the_final_status_is_repeated_while_the_world_lingers(zenoh_settings, bus):
    """A listener that missed the one final put still hears it: the same status again every
    REPEAT_FINAL_S until linger_s is over, and nothing after."""
    # 2 s: however a loaded machine stretches the sleeps between repeats, one falls in it
    settings = _realtime(zenoh_settings, episode_time_limit_s=0.3, linger_s=2.0)
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        final = await WorldNode(settings, wbus).run(asyncio.Event())
    finals = []
    while len(finals) < 2:  # the first put (if this listener heard it) and a repeat
        s = await status.get(WAIT_S)
        if s.state != "running":
            finals.append(s)
    while status.pending():  # the rest already here (more may still be in flight)
        s = await status.get(WAIT_S)
        finals += [s] if s.state != "running" else []
    assert all(s == final for s in finals)
    # the first put + a repeat every REPEAT_FINAL_S within linger_s, no more
    assert len(finals) <= 1 + round(settings.linger_s / REPEAT_FINAL_S)


def test_module_entry_point_help():
    out = subprocess.run(
        [sys.executable, "-m", "services.world", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "--scenario" in out.stdout and "--mode" in out.stdout


async def test_service_process_runs_an_episode(zenoh_env, bus):
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    env = dict(
        zenoh_env,
        EAMP_WORLD_WAIT_FOR="",
        EAMP_WORLD_COMMAND_TIMEOUT_S="0.05",
        EAMP_WORLD_LINGER_S="0",
    )
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "services.world",
        "--scenario",
        "highway-brake",
        "--seed",
        "2",
        "--mode",
        "lockstep",
        "--time-limit-s",
        "0.5",
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        final = await final_status(status, timeout_s=60.0)
        rc = await asyncio.wait_for(proc.wait(), 30.0)
    finally:
        if proc.returncode is None:
            proc.kill()
    assert rc == 0
    assert final.scenario == "highway-brake" and final.seed == 2
    assert final.state == "timeout" and final.metrics is not None
    assert final.metrics.watchdog_stops == 10  # nobody sent commands


def test_bad_scenario_exits_with_a_clear_error():
    out = subprocess.run(
        [sys.executable, "-m", "services.world", "--scenario", "nope"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "unknown scenario 'nope'" in out.stderr


def test_bad_setting_exits_with_a_clear_error():
    out = subprocess.run(
        [sys.executable, "-m", "services.world", "--mode", "fast"],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, EAMP_WORLD_SEED="x"),
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "mode (EAMP_WORLD_MODE)" in out.stderr and "'fast'" in out.stderr
    assert "seed (EAMP_WORLD_SEED)" in out.stderr


async def test_stop_signal_ends_with_aborted_status(zenoh_settings, bus):
    settings = WorldSettings(
        scenario="logistics-easy", wait_for=[], linger_s=0.0, zenoh=zenoh_settings
    )
    ticks = bus.subscribe(bus.keys.tick, WorldTick, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        await announced(bus, wbus, "listener")  # tick 0 reaches this test
        stop = asyncio.Event()
        task = asyncio.create_task(WorldNode(settings, wbus).run(stop))
        assert (await ticks.get(10.0)).tick == 0
        stop.set()  # nobody answers tick 0; the world must not wait for its long timeout
        final = await asyncio.wait_for(task, 10.0)
    assert final.state == "aborted" and final.metrics is not None and final.tick == 0
    assert final.reason.startswith("stopped at t=0.00s; commands ok=0")


async def test_a_stop_while_waiting_for_the_services_is_no_start_timeout(zenoh_settings, bus):
    """Ctrl-C before anyone came: the world was stopped, it did not time out (whose exit
    status, 3, says the services never came)."""
    settings = WorldSettings(
        scenario="logistics-easy",
        wait_for=["nobody"],
        start_timeout_s=60.0,
        start_anyway=True,  # a timeout would start the episode anyway; a stop must not
        linger_s=0.0,
        zenoh=zenoh_settings,
    )
    ticks = bus.subscribe(bus.keys.tick, WorldTick, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        stop = asyncio.Event()
        task = asyncio.create_task(WorldNode(settings, wbus).run(stop))
        await asyncio.sleep(1.0)  # waiting for "nobody"
        stop.set()
        final = await asyncio.wait_for(task, 10.0)
    assert (final.state, final.reason) == ("aborted", "stopped before tick 0")
    with pytest.raises(TimeoutError):
        await ticks.get(0.5)  # no episode was started


async def _short_episode(zenoh_settings, bus, camera: str, ask=None) -> dict:
    """21 lockstep ticks of logistics-hard with fixed commands: what was published, and
    (camera "query") the replies to ``ask(tick) -> [CameraRequest]`` sent before each
    command."""
    # the world starts once it sees this listener's token, declared after its subscriptions
    # (so seen after them): a name of its own per episode, as the token stays up
    listener = f"listener-{camera}"
    settings = WorldSettings(
        scenario="logistics-hard",
        seed=3,
        wait_for=[listener],
        start_timeout_s=WAIT_S,
        episode_time_limit_s=1.05,  # ticks 0..20, then it ends
        linger_s=0.0,
        camera=camera,
        camera_history_ticks=16,
        zenoh=zenoh_settings,
    )
    k = bus.keys
    ticks, egos, objs, cams = _sensor_subscriptions(bus)
    bus.declare_alive(listener)
    out: dict = {"egos": [], "objects": [], "modes": set(), "replies": []}
    async with Bus(zenoh_settings, service="world") as wbus:
        node = WorldNode(settings, wbus)
        task = asyncio.create_task(node.run(asyncio.Event()))
        while True:
            try:
                t = await ticks.get(10.0)
            except TimeoutError:
                break
            out["modes"].add(t.camera)
            out["egos"].append((await egos.get(5.0)).model_dump())
            out["objects"].append((await objs.get(5.0)).model_dump())
            for req in ask(t) if ask else []:
                try:
                    out["replies"].append(
                        await bus.query(k.camera_query, req, CameraFrames, timeout_s=5.0)
                    )
                except QueryError as exc:
                    out["replies"].append(exc)
            bus.publish(k.command, cmd(t.tick, speed=2.0, steer=0.05))
            if t.tick >= 20:
                break
        await asyncio.wait_for(task, 10.0)
    # streamed: a frame per tick (the last ones may still be in flight); else none
    want = len(out["egos"]) if camera == "stream" else 0
    out["frames"] = [await cams.get(WAIT_S) for _ in range(want)]
    while cams.pending():  # any more already here
        out["frames"].append(await cams.get(WAIT_S))
    for s in (ticks, egos, objs, cams):
        s.close()
    out["served"] = node.counters.frames_served
    return out


async def test_camera_modes_publish_or_serve_the_same_frames_and_simulation(zenoh_settings, bus):
    def ask(t: WorldTick) -> list[CameraRequest]:
        if t.tick == 20:  # history 16: ticks 5..20 are kept; 2, 3 are gone, 21 not reached
            return [
                CameraRequest(sim_time_s=t.sim_time_s, ticks=[20, 2, 5, 5, 21, 3, 12]),
                CameraRequest(sim_time_s=t.sim_time_s, ticks=[4], episode_id="another"),
            ]
        return [CameraRequest(sim_time_s=t.sim_time_s, ticks=[t.tick])] if t.tick == 0 else []

    stream = await _short_episode(zenoh_settings, bus, "stream")
    query = await _short_episode(zenoh_settings, bus, "query", ask)
    off = await _short_episode(zenoh_settings, bus, "off")
    assert stream["modes"] == {"stream"} and query["modes"] == {"query"}
    assert off["modes"] == {"off"}
    assert len(stream["frames"]) == len(stream["egos"]) == 21
    assert query["frames"] == [] and off["frames"] == []  # nothing on the camera topic
    # rendering never feeds back into the world, whatever the mode
    assert query["egos"] == stream["egos"] == off["egos"]
    assert query["objects"] == stream["objects"] == off["objects"]
    first, kept, other = query["replies"]
    streamed = {f.tick: f for f in stream["frames"]}
    assert [f.tick for f in first.frames] == [0] and first.frames[0] == streamed[0]
    # kept ticks only, once each, oldest first, byte for byte the streamed frames
    assert [f.tick for f in kept.frames] == [5, 12, 20]
    assert all(f == streamed[f.tick] for f in kept.frames)
    assert isinstance(other, QueryError) and "another" in str(other)
    assert query["served"] == 4
