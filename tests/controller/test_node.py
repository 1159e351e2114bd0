"""The controller node over real Zenoh: the test plays the world, trigger and strategy."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from shared.bus import Bus
from shared.messages import (
    ControlCommand,
    EgoState,
    LockstepAck,
    ObjectList,
    Strategy,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)
from tests.controller.canned import obj, straight_route

ROOT = Path(__file__).resolve().parents[2]
DT = 0.05


@pytest.fixture
def controller_proc(zenoh_env, request):
    """The controller service, logging at WARNING (a test's ``log_level`` mark says else)."""
    env = dict(zenoh_env, EAMP_CONTROLLER_HOLD_S="1.0", EAMP_CONTROLLER_LOCKSTEP_WAIT_S="20")
    mark = request.node.get_closest_marker("log_level")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.controller",
            "--log-level",
            mark.args[0] if mark else "WARNING",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    yield proc
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


async def _wait_alive(bus: Bus, proc: subprocess.Popen, service: str) -> None:
    deadline = time.monotonic() + 40.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"controller exited: {proc.stderr.read().decode()[-2000:]}")
        if service in await bus.alive_services(timeout_s=0.5):
            return
        await asyncio.sleep(0.2)
    raise AssertionError("controller never became alive")


async def test_node_lockstep_one_command_per_tick(bus: Bus, controller_proc):
    keys = bus.keys
    commands = bus.subscribe(keys.command, ControlCommand, "queue")
    # its token follows its subscriptions on the same link: what is published now reaches it
    await _wait_alive(bus, controller_proc, "controller")
    bus.publish(keys.route, straight_route())
    x, speed = 0.0, 3.0
    n_trig = n_dec = 0
    got: list[ControlCommand] = []
    for k in range(8):
        t = k * DT
        if k == 3:  # malformed payloads on every input are dropped; the tick still completes
            for key in (keys.ego, keys.objects, keys.trigger, keys.decision, keys.tick):
                bus.put_raw(key, b"\x00not msgpack")
            bus.put_raw(keys.lockstep("strategy"), b"\x81\xa4tick\xa3bad")  # {"tick": "bad"}
        bus.publish(
            keys.ego, EgoState(sim_time_s=t, tick=k, x_m=x, y_m=0.0, yaw_rad=0.0, speed_mps=speed)
        )
        bus.publish(keys.objects, ObjectList(sim_time_s=t, tick=k, objects=[obj(1, 30.0, 0.0)]))
        bus.publish(
            keys.tick, WorldTick(sim_time_s=t, tick=k, dt_s=DT, mode="lockstep", episode_id="ep")
        )
        if k == 1:
            bus.publish(
                keys.trigger,
                TriggerEvent(
                    sim_time_s=t, eval_id=0, raw=True, filtered=True, policy="pcset", latency_ms=0.0
                ),
            )
            n_trig += 1
        if k == 6:  # an event the trigger counts but the controller cannot decode
            bus.put_raw(keys.trigger, b"\x81\xa8eval_id\xa3bad")
            n_trig += 1
        # tick 5: the trigger went on without tick 5's objects (its wait ran out)
        gaps = ["objects"] if k == 5 else []
        bus.publish(
            keys.lockstep("trigger"),
            LockstepAck(
                sim_time_s=t,
                service="trigger",
                tick=k,
                published=n_trig,
                episode_id="ep",
                gaps=gaps,
            ),
        )
        if k == 2:
            # the strategy acks one decision it has not delivered yet: the node must wait
            bus.publish(
                keys.lockstep("strategy"),
                LockstepAck(
                    sim_time_s=t, service="strategy", tick=k, published=n_dec + 1, episode_id="ep"
                ),
            )
            with pytest.raises(TimeoutError):
                await commands.get(timeout_s=0.5)
            bus.publish(
                keys.decision,
                StrategyDecision(
                    sim_time_s=t,
                    strategy=Strategy.STOP,
                    confidence=0.9,
                    backend="test",
                    latency_ms=100.0,
                ),
            )  # effective at 0.2 s = tick 4
            n_dec += 1
        else:
            bus.publish(
                keys.lockstep("strategy"),
                LockstepAck(
                    sim_time_s=t, service="strategy", tick=k, published=n_dec, episode_id="ep"
                ),
            )
        cmd = await commands.get(timeout_s=15.0)
        assert cmd.tick == k
        got.append(cmd)
        x += cmd.speed_mps * DT
        speed = cmd.speed_mps
    assert all(c.solver_status == "ok" and c.fallback is None for c in got)
    assert [c.active_strategy for c in got] == [None] * 4 + [Strategy.STOP] * 4
    assert all(c.solve_ms > 0 for c in got)
    # ticks 6 and 7 went without the lost event (the wait would otherwise run out on every
    # later tick)
    assert [c.lockstep_gaps for c in got] == [[]] * 5 + [
        ["trigger:objects"],
        ["trigger:lost:1"],
        ["trigger:lost:1"],
    ]
    assert all(c.episode_id == "ep" for c in got)  # the tick's: a world tells a late one
    with contextlib.suppress(TimeoutError):
        extra = await commands.get(timeout_s=0.3)
        raise AssertionError(f"unexpected extra command {extra}")


async def test_node_waits_for_an_ack_stamped_with_the_ticks_time_and_logs_why(
    bus: Bus, controller_proc
):
    """A replacement trigger's ack with the time of the data before the tick is not taken
    as the tick's (the barrier would let a tick pass that the trigger has not finished):
    the node waits for the right one and its log says why, once."""
    keys = bus.keys
    for svc in ("trigger", "strategy"):
        bus.declare_alive(svc)  # alive: the node waits for them, not past them
    commands = bus.subscribe(keys.command, ControlCommand, "queue")
    await _wait_alive(bus, controller_proc, "controller")
    bus.publish(keys.route, straight_route())
    for k in range(2):
        t = k * DT
        ego = EgoState(sim_time_s=t, tick=k, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=0.0)
        bus.publish(keys.ego, ego)
        bus.publish(keys.objects, ObjectList(sim_time_s=t, tick=k, objects=[]))
        tick = WorldTick(sim_time_s=t, tick=k, dt_s=DT, mode="lockstep", episode_id="e")
        bus.publish(keys.tick, tick)
        for svc in ("strategy", "trigger"):
            # tick 1's trigger ack carries tick 0's time, as a service that stamps the
            # time of the data it used would
            stamp = 0.0 if svc == "trigger" else t
            ack = LockstepAck(sim_time_s=stamp, service=svc, tick=k, published=0, episode_id="e")
            bus.publish(keys.lockstep(svc), ack)
        if k == 1:
            for _ in range(2):
                with pytest.raises(TimeoutError):
                    await commands.get(timeout_s=1.0)
                bus.publish(keys.lockstep("trigger"), ack)  # again: still not tick 1's
            bus.publish(keys.lockstep("trigger"), ack.model_copy(update={"sim_time_s": t}))
        cmd = await commands.get(timeout_s=15.0)
        assert cmd.tick == k and cmd.lockstep_gaps == []
    controller_proc.terminate()
    _, err = controller_proc.communicate(timeout=15)
    lines = [ln for ln in err.decode().splitlines() if "ack ignored" in ln]
    assert len(lines) == 1, err.decode()[-2000:]
    assert "trigger" in lines[0] and "sim_time_s 0 is not the tick's 0.05" in lines[0]


async def test_a_world_whose_tick_is_not_the_plans_is_warned_of_once_an_episode(
    bus: Bus, controller_proc
):
    """A world of one's own at 10 Hz: the SMPC still plans its first step for 0.05 s, so
    its log says so at that episode's start, and not for an episode at 20 Hz."""
    keys = bus.keys
    for svc in ("trigger", "strategy"):
        bus.declare_alive(svc)
    commands = bus.subscribe(keys.command, ControlCommand, "queue")
    await _wait_alive(bus, controller_proc, "controller")
    for episode, dt, ticks in (("ten-hz", 0.1, 2), ("twenty-hz", DT, 1)):
        bus.publish(keys.route, straight_route())  # (a new episode forgets the last one's)
        for k in range(ticks):
            t = k * dt
            ego = EgoState(sim_time_s=t, tick=k, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=0.0)
            bus.publish(keys.ego, ego)
            bus.publish(keys.objects, ObjectList(sim_time_s=t, tick=k, objects=[]))
            tick = WorldTick(sim_time_s=t, tick=k, dt_s=dt, mode="lockstep", episode_id=episode)
            bus.publish(keys.tick, tick)
            for svc in ("trigger", "strategy"):
                ack = LockstepAck(
                    sim_time_s=t, service=svc, tick=k, published=0, episode_id=episode
                )
                bus.publish(keys.lockstep(svc), ack)
            cmd = await commands.get(timeout_s=15.0)
            assert (cmd.episode_id, cmd.tick) == (episode, k)
    controller_proc.terminate()
    _, err = controller_proc.communicate(timeout=15)
    lines = [ln for ln in err.decode().splitlines() if "the world ticks every" in ln]
    assert len(lines) == 1, err.decode()[-2000:]
    assert "every 0.1 s" in lines[0] and "for 0.05 s" in lines[0]


@pytest.mark.log_level("INFO")  # the wait's timeout is an INFO line
async def test_a_tick_whose_objects_came_malformed_goes_without_them_at_once(
    bus: Bus, controller_proc
):
    """A world of one's own that sends a tick's objects in a shape that does not validate:
    the tick is solved without them and says so, not after the lockstep wait (20 s here)."""
    keys = bus.keys
    for svc in ("trigger", "strategy"):
        bus.declare_alive(svc)
    commands = bus.subscribe(keys.command, ControlCommand, "queue")
    await _wait_alive(bus, controller_proc, "controller")
    bus.publish(keys.route, straight_route())
    got = []
    for k in range(3):
        t = k * DT
        ego = EgoState(sim_time_s=t, tick=k, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=0.0)
        bus.publish(keys.ego, ego)
        if k == 1:  # an object without its class, its size or its confidence
            objects = {"sim_time_s": t, "tick": k, "objects": [{"id": 1, "x_m": 9.0}]}
            bus.put_raw(keys.objects, msgpack.packb(objects))
        else:
            bus.publish(keys.objects, ObjectList(sim_time_s=t, tick=k, objects=[]))
        bus.publish(keys.tick, WorldTick(sim_time_s=t, tick=k, dt_s=DT, mode="lockstep"))
        for svc in ("trigger", "strategy"):
            ack = LockstepAck(sim_time_s=t, service=svc, tick=k, published=0)
            bus.publish(keys.lockstep(svc), ack)
        got.append(await commands.get(timeout_s=40.0))  # (past the wait, were it waited out)
    assert [(c.tick, c.lockstep_gaps) for c in got] == [(0, []), (1, ["objects:lost"]), (2, [])]
    controller_proc.terminate()
    _, err = controller_proc.communicate(timeout=15)
    assert "episode start" in err.decode()  # (INFO lines are there)
    assert "lockstep wait timed out" not in err.decode(), err.decode()[-2000:]
    assert "dropped payload on" in err.decode()  # and the drop is in the log


def test_no_upstream_whose_ack_follows_a_gone_ones_is_waited_for() -> None:
    from services.controller.node import not_waited_for

    chain = ["trigger", "strategy"]
    assert not_waited_for(chain, set()) == set()
    assert not_waited_for(chain, {"trigger"}) == {"trigger", "strategy"}
    assert not_waited_for(chain, {"strategy"}) == {"strategy"}  # the trigger still acks
    assert not_waited_for(["strategy", "trigger"], {"strategy"}) == {"strategy"}  # any order


async def test_a_gone_trigger_and_the_strategy_after_it_are_waited_for_again_when_it_is_back(
    bus: Bus, controller_proc, zenoh_settings
):
    """Tick 1: the trigger's token is gone, so neither it nor the strategy (which acks after
    it) is waited for. Tick 2: the token is back; its ack, then the strategy's, come after
    the tick, and the command waits for both."""
    keys = bus.keys
    bus.declare_alive("strategy")
    trigger = Bus(zenoh_settings, service="trigger")
    await trigger.__aenter__()
    trigger.declare_alive("trigger")
    commands = bus.subscribe(keys.command, ControlCommand, "queue")
    await _wait_alive(bus, controller_proc, "controller")
    bus.publish(keys.route, straight_route())

    def world(k: int) -> None:
        t = k * DT
        ego = EgoState(sim_time_s=t, tick=k, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=0.0)
        bus.publish(keys.ego, ego)
        bus.publish(keys.objects, ObjectList(sim_time_s=t, tick=k, objects=[]))
        bus.publish(
            keys.tick, WorldTick(sim_time_s=t, tick=k, dt_s=DT, mode="lockstep", episode_id="e")
        )

    def ack(svc: str, k: int) -> None:
        a = LockstepAck(sim_time_s=k * DT, service=svc, tick=k, published=0, episode_id="e")
        bus.publish(keys.lockstep(svc), a)

    world(0)
    ack("trigger", 0)
    ack("strategy", 0)
    assert (await commands.get(timeout_s=15.0)).lockstep_gaps == []
    await trigger.__aexit__(None, None, None)  # its token vanishes
    world(1)  # no ack comes: the strategy cannot ack without the trigger's
    cmd = await commands.get(timeout_s=15.0)
    assert cmd.tick == 1 and set(cmd.lockstep_gaps) == {"ack:trigger", "ack:strategy"}
    trigger = Bus(zenoh_settings, service="trigger")
    await trigger.__aenter__()
    try:
        trigger.declare_alive("trigger")
        # seen here, so seen by the node: the router sent it the token before this reply
        # and sends it tick 2 after, on the same connection
        while "trigger" not in await bus.alive_services(timeout_s=0.5):
            await asyncio.sleep(0.05)
        world(2)
        with pytest.raises(TimeoutError):
            await commands.get(timeout_s=1.5)  # waits for the trigger again
        ack("trigger", 2)
        with pytest.raises(TimeoutError):
            await commands.get(timeout_s=1.5)  # and for the strategy after it
        ack("strategy", 2)
        cmd = await commands.get(timeout_s=15.0)
        assert cmd.tick == 2 and cmd.lockstep_gaps == []
    finally:
        await trigger.__aexit__(None, None, None)
