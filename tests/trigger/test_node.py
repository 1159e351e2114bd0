"""The trigger node over real Zenoh in lockstep: the test plays the world.

For each tick it publishes the camera frame, ego state and objects, then WorldTick, and
checks the TriggerEvents and the LockstepAck (with the episode's published count).
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

import pytest

from services.trigger.node import TriggerNode
from services.trigger.policies import build_policy
from services.trigger.settings import TriggerSettings
from shared.bus import Bus
from shared.messages import (
    CameraFrame,
    CameraFrames,
    CameraRequest,
    LockstepAck,
    ObjectClass,
    TriggerEvent,
    WorldTick,
)
from tests.support.standins import Reply
from tests.support.waiting import announced
from tests.trigger.helpers import DT_S, ego, jpeg_frame, obj, objects


class World:
    """The test's side of the protocol."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.keys = bus.keys
        self.acks = bus.subscribe(self.keys.lockstep("trigger"), LockstepAck, "queue")
        self.events = bus.subscribe(self.keys.trigger, TriggerEvent, "queue")
        self.got: list[TriggerEvent] = []

    async def tick(self, k: int, episode: str = "ep1", frame: bool | bytes = True, objs=None):
        if frame is True:
            self.bus.publish(self.keys.camera, jpeg_frame(k, shade=k))
        elif isinstance(frame, bytes):
            self.bus.put_raw(self.keys.camera, frame)
        self.bus.publish(self.keys.ego, ego(k))
        self.bus.publish(self.keys.objects, objs if objs is not None else objects(k, obj(1)))
        self.bus.publish(
            self.keys.tick,
            WorldTick(sim_time_s=k * DT_S, tick=k, dt_s=DT_S, mode="lockstep", episode_id=episode),
        )
        ack = await self.acks.get(10.0)
        assert (ack.service, ack.tick, ack.episode_id) == ("trigger", k, episode)
        while len(self.got) < ack.published + self._base:
            self.got.append(await self.events.get(10.0))
        return ack

    _base = 0

    def new_episode(self) -> None:
        self._base = len(self.got)


@pytest.fixture
async def world(bus: Bus) -> World:
    return World(bus)


async def start_node(
    zenoh_settings, observer: Bus, **kw
) -> tuple[TriggerNode, asyncio.Task, asyncio.Event, Bus]:
    """A trigger node on its own session, once ``observer`` (the test's world) reaches it."""
    settings = TriggerSettings(zenoh=zenoh_settings, **kw)
    policy = await asyncio.to_thread(build_policy, settings)
    nbus = Bus(zenoh_settings, service="trigger")
    await nbus.open()
    node = TriggerNode(nbus, settings, policy)
    stop = asyncio.Event()
    task = asyncio.create_task(node.run(stop))
    await node.ready.wait()
    await announced(nbus, observer, "trigger")
    return node, task, stop, nbus


async def stop_node(task: asyncio.Task, stop: asyncio.Event, nbus: Bus) -> None:
    stop.set()
    await asyncio.wait_for(task, 10)
    await nbus.close()


async def test_pcset_lockstep_events_acks_and_malformed_frames(
    world: World, zenoh_settings, openai_standin
) -> None:
    answers = ["0", "1: car brakes", "1: car brakes", "not an answer", "0", "1: x", "1: y", "0"]
    openai_standin.push(*[Reply.answer(a) for a in answers])
    node, task, stop, nbus = await start_node(
        zenoh_settings,
        world.bus,
        policy="pcset",
        backend="openai",
        openai_base_url=openai_standin.base_url,
        rate_hz=20.0,
        k=2,
        m=2,
        latency="paper",
        lockstep_wait_s=10.0,  # lost inputs are not waited for: a bound, not a pace
    )
    try:
        for k in range(5):
            ack = await world.tick(k)
            assert ack.published == k + 1 and ack.gaps == []
        # tick 5: a payload that is not a CameraFrame at all; tick 6: valid message, corrupt JPEG
        lost = await world.tick(5, frame=b"\x93garbage")
        bad = jpeg_frame(6).model_copy(update={"data": b"\xff\xd8broken"})
        broken = await world.tick(6, frame=_raw(bad))
        ack = await world.tick(7)
    finally:
        await stop_node(task, stop, nbus)
    assert ack.published == 8 and ack.gaps == []
    # each went on without its frame at once (lost, not late), and its ack says so (not
    # exact lockstep)
    assert lost.gaps == ["frame:lost"] and broken.gaps == ["frame:lost"]
    ev = world.got
    assert [e.eval_id for e in ev] == list(range(8))
    assert "".join("1" if e.raw else "0" for e in ev) == "01100110"
    assert "".join("1" if e.filtered else "0" for e in ev) == "00100010"
    assert ev[2].description == "car brakes"
    assert all(e.policy == "pcset" and e.backend == "openai" for e in ev)
    assert all(e.latency_ms == 333.0 for e in ev)
    assert [round(e.sim_time_s, 3) for e in ev] == [round(k * DT_S, 3) for k in range(8)]
    assert nbus.drops.counts[nbus.keys.camera] == 2  # both bad frames dropped and counted
    assert node.stats["frame_errors"] == 1 and node.stats["lost_inputs"] == 2
    assert node.stats["missing_inputs"] == 0  # neither was waited for
    assert node.engine.policy.gate.stats["unparseable"] == 1
    assert len(openai_standin.requests) == 8  # evaluations on ticks 5, 6 used older frames


def _raw(frame) -> bytes:
    from shared.codec import encode

    return encode(frame)


async def test_confidence_policy_rate_and_new_episode(world: World, zenoh_settings) -> None:
    _node, task, stop, nbus = await start_node(zenoh_settings, world.bus, policy="confidence")
    unknown = obj(2, 0.3, cls=ObjectClass.UNKNOWN)
    try:
        for k in range(16):
            objs = objects(k, obj(1), unknown) if 10 <= k <= 14 else None
            ack = await world.tick(k, objs=objs)
            assert ack.published == len([t for t in (0, 7, 14) if t <= k])
        world.new_episode()
        ack0 = await world.tick(0, episode="ep2")
        ack1 = await world.tick(1, episode="ep2")
    finally:
        await stop_node(task, stop, nbus)
    first = world.got[:3]
    assert [round(e.sim_time_s / DT_S) for e in first] == [0, 7, 14]
    assert [e.filtered for e in first] == [False, False, True]
    assert "confidence 0.30" in first[2].description
    assert (ack0.published, ack1.published) == (1, 1)  # the count restarts per episode
    assert world.got[3].eval_id == 0


def test_service_help() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.trigger", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "EAMP_TRIGGER_" in out.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--k", "1", "--m", "2"], "EAMP_TRIGGER_M (2) must be <= EAMP_TRIGGER_K (1)"),
        (["--rate-hz", "0"], "rate_hz (EAMP_TRIGGER_RATE_HZ)"),
        (["--policy", "foo"], "unknown policy 'foo' (EAMP_TRIGGER_POLICY or --policy); known:"),
        (["--checkpoint", "/nonexistent/gate.pt"], "/nonexistent/gate.pt not found"),
    ],
)
def test_bad_configuration_is_a_clean_error(args: list[str], message: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.trigger", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert message in out.stderr


async def test_service_process_in_lockstep(world: World, zenoh_env) -> None:
    env = dict(zenoh_env, EAMP_TRIGGER_POLICY="periodic", EAMP_TRIGGER_PERIOD_S="0.5")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.trigger", "--latency", "paper"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30
        while "trigger" not in await world.bus.alive_services(0.5):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "trigger service never came up"
        for k in range(15):
            await world.tick(k)
    finally:
        proc.terminate()
        proc.wait(10)
    assert proc.returncode == 0
    fired = [round(e.sim_time_s / DT_S) for e in world.got if e.filtered]
    assert fired == [0, 14] and len(world.got) == 3  # evaluations at ticks 0, 7, 14


class QueryWorld(World):
    """The world side in camera mode query: no frame is published, the queryable serves
    the frames of the ticks asked for (all ticks so far are kept)."""

    def __init__(self, bus: Bus, serve: bool = True) -> None:
        super().__init__(bus)
        self.asked: list[list[int]] = []
        self.kept: dict[int, CameraFrame] = {}
        if serve:  # (else: a world whose camera queryable never answers)
            bus.serve(self.keys.camera_query, CameraRequest, self._serve)

    async def _serve(self, req: CameraRequest) -> CameraFrames:
        self.asked.append(req.ticks)
        frames = [self.kept[t] for t in sorted(req.ticks) if t in self.kept]
        return CameraFrames(sim_time_s=0.0, episode_id=req.episode_id, frames=frames)

    async def tick(self, k: int, episode: str = "ep1", frame=True, objs=None, camera="query"):
        self.kept[k] = jpeg_frame(k, shade=k)
        self.bus.publish(self.keys.ego, ego(k))
        self.bus.publish(self.keys.objects, objs if objs is not None else objects(k, obj(1)))
        self.bus.publish(
            self.keys.tick,
            WorldTick(
                sim_time_s=k * DT_S,
                tick=k,
                dt_s=DT_S,
                mode="lockstep",
                episode_id=episode,
                camera=camera,
            ),
        )
        ack = await self.acks.get(10.0)
        while len(self.got) < ack.published + self._base:
            self.got.append(await self.events.get(10.0))
        return ack


async def start_gate(zenoh_settings, observer: Bus, standin, wait_s: float):
    """A PC-SET trigger at 3 Hz whose gate is the OpenAI stand-in (it records the images)."""
    return await start_node(
        zenoh_settings,
        observer,
        policy="pcset",
        backend="openai",
        openai_base_url=standin.base_url,
        rate_hz=3.0,
        lockstep_wait_s=wait_s,
    )


async def test_camera_query_mode_gives_the_gate_the_streamed_clips(
    bus: Bus, zenoh_settings, openai_standin
) -> None:
    """The same 16 ticks streamed and with frames on request: the gate sees the same
    images, and only the frames of the evaluated clips are asked for."""
    seen = {}
    for mode in ("stream", "query"):
        openai_standin.reset()
        openai_standin.push(*[Reply.answer("0")] * 3)
        world = World(bus) if mode == "stream" else QueryWorld(bus)
        node, task, stop, nbus = await start_gate(zenoh_settings, bus, openai_standin, 2.0)
        try:
            for k in range(16):
                await world.tick(k, episode=f"ep-{mode}")
        finally:
            await stop_node(task, stop, nbus)
        seen[mode] = [r.images for r in openai_standin.requests]
        assert node.stats["missing_inputs"] == 0 and node.stats.get("tick_errors", 0) == 0
        world.acks.close()
        world.events.close()
    assert len(seen["stream"]) == 3 and seen["query"] == seen["stream"]  # evals at 0, 7, 14
    assert world.asked == [[0], [1, 4, 7], [8, 11, 14]]
    assert node.stats["frames_queried"] == 7


async def test_camera_query_failure_evaluates_on_the_frames_it_has(
    bus: Bus, zenoh_settings, openai_standin
) -> None:
    """No queryable answers: every tick is still acked and the failure counted; with no
    frame at all the gate has nothing to evaluate, so the next tick asks again."""
    openai_standin.push(*[Reply.answer("0")] * 3)
    world = QueryWorld(bus, serve=False)
    node, task, stop, nbus = await start_gate(zenoh_settings, bus, openai_standin, 0.3)
    try:
        for k in range(2):
            assert (await world.tick(k, episode="ep")).tick == k
    finally:
        await stop_node(task, stop, nbus)
    assert node.stats["camera_query_errors"] == 2 and node.stats.get("tick_errors", 0) == 0
    assert openai_standin.requests == []
