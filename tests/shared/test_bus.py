"""The bus over real Zenoh sessions on loopback, across two processes."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from shared import messages as m
from shared.bus import Bus
from shared.codec import encode
from tests.shared.samples import camera, ego, samples
from tests.support.waiting import announced, until


async def wait_alive(bus: Bus, name: str, present: bool = True, timeout_s: float = 15.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while (name in await bus.alive_services(0.5)) != present:
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"{name} alive={not present} after {timeout_s} s")
        await asyncio.sleep(0.1)


@pytest.fixture
def echo_process(zenoh_env):
    proc = subprocess.Popen([sys.executable, "-m", "tests.shared.echo_peer"], env=zenoh_env)
    yield proc
    proc.kill()
    proc.wait()


async def test_every_message_round_trips_through_another_process(bus, echo_process):
    await wait_alive(bus, "echo")
    ns = bus.keys.ns
    subs = {
        type(s).__name__: bus.subscribe(f"{ns}/echo/{type(s).__name__}", type(s)) for s in samples()
    }
    async with Bus(bus.settings, "observer") as observer:  # the echo replies to our subscriptions
        await announced(bus, observer, "test")
    for msg in samples():
        bus.publish(f"{ns}/in/{type(msg).__name__}", msg)
    for msg in samples():
        got = await subs[type(msg).__name__].get(timeout_s=10.0)
        assert got == msg


async def test_garbage_and_wrong_schema_are_dropped_counted_and_told(zenoh_settings):
    async with Bus(zenoh_settings) as pub, Bus(zenoh_settings) as sub_bus:
        key = sub_bus.keys.ego
        lost: list[str] = []
        sub = sub_bus.subscribe(key, m.EgoState, on_drop=lambda k, _payload: lost.append(k))
        await announced(sub_bus, pub, "sub")
        pub.put_raw(key, b"\x00\x01 not msgpack at all")
        pub.put_raw(key, encode(camera()))  # valid msgpack, wrong schema
        pub.put_raw(key, b"\x93\x01\x02\x03")  # msgpack array, not a map
        pub.publish(key, ego(tick=9))
        got = await sub.get(timeout_s=5.0)
        assert got.tick == 9
        assert sub_bus.drops.counts[key] == 3
        assert lost == [key] * 3  # told on the event loop, before the next good message
        pub.publish(key, ego(tick=10))
        assert (await sub.get(timeout_s=5.0)).tick == 10


async def test_slow_consumer_on_sensor_topic_gets_newest_not_backlog(zenoh_settings):
    async with Bus(zenoh_settings) as pub, Bus(zenoh_settings) as sub_bus:
        key = sub_bus.keys.camera
        sub = sub_bus.subscribe(key, m.CameraFrame, policy="latest")
        await announced(sub_bus, pub, "sub")
        for tick in range(50):
            pub.publish(key, camera(tick=tick))
        # Let every sample arrive while the consumer is "busy".
        deadline = asyncio.get_running_loop().time() + 5.0
        while (
            sub.last is None or sub.last.tick != 49
        ) and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.05)
        assert sub.pending() == 1
        assert (await sub.get(timeout_s=1.0)).tick == 49
        assert sub.overwritten >= 40
        assert sub.pending() == 0


async def test_control_topic_queue_keeps_every_message(zenoh_settings):
    async with Bus(zenoh_settings) as pub, Bus(zenoh_settings) as sub_bus:
        key = sub_bus.keys.command
        sub = sub_bus.subscribe(key, m.ControlCommand, policy="queue")
        await announced(sub_bus, pub, "sub")
        for tick in range(200):
            pub.publish(
                key, m.ControlCommand(sim_time_s=0.0, tick=tick, speed_mps=1.0, steer_rad=0.0)
            )
        ticks = [(await sub.get(timeout_s=5.0)).tick for _ in range(200)]
        assert ticks == list(range(200))


async def test_liveliness_token_follows_the_process(bus, echo_process):
    await wait_alive(bus, "echo", present=True)
    echo_process.kill()
    echo_process.wait()
    await wait_alive(bus, "echo", present=False)


async def test_request_reply_and_bad_request(zenoh_settings):
    async with Bus(zenoh_settings) as server, Bus(zenoh_settings) as client:

        async def handler(req: m.EgoState) -> m.EgoState:
            return req.model_copy(update={"tick": req.tick + 1})

        server.serve(server.keys.strategy_query, m.EgoState, handler)
        await announced(server, client, "server")
        rep = await client.query(client.keys.strategy_query, ego(tick=4), m.EgoState)
        assert rep.tick == 5
        from shared.bus import QueryError

        with pytest.raises(QueryError, match=r"invalid eamp\.EgoState"):
            await client.query(client.keys.strategy_query, camera(), m.EgoState)


async def test_callback_subscription_gets_every_message_in_order_on_the_loop(zenoh_settings):
    async with Bus(zenoh_settings) as pub, Bus(zenoh_settings) as sub_bus:
        key = sub_bus.keys.ego
        loop = asyncio.get_running_loop()
        got: list[int] = []
        on_loop: list[bool] = []

        def on_message(msg: m.EgoState) -> None:
            on_loop.append(asyncio.get_running_loop() is loop)
            if msg.tick == 3:
                raise RuntimeError("a failing callback must not silence the topic")
            got.append(msg.tick)

        sub = sub_bus.subscribe(key, m.EgoState, callback=on_message)
        await announced(sub_bus, pub, "sub")
        pub.put_raw(key, b"\x00 garbage")
        for k in range(8):
            pub.publish(key, ego(tick=k))
        deadline = loop.time() + 10.0
        while len(got) < 7 and loop.time() < deadline:
            await asyncio.sleep(0.02)
        assert got == [0, 1, 2, 4, 5, 6, 7]
        assert all(on_loop) and len(on_loop) == 8
        assert sub.received == 8 and sub.pending() == 0 and sub.last.tick == 7
        assert sub_bus.drops.counts[key] == 1


async def test_unsubscribe_stops_delivery_and_ends_the_iterator(zenoh_settings):
    async with Bus(zenoh_settings, "a") as a, Bus(zenoh_settings, "b") as b:
        gone = a.subscribe(a.keys.ego, m.EgoState, "queue")
        kept = a.subscribe(a.keys.ego, m.EgoState, "queue")
        await announced(a, b, "a")
        b.publish(b.keys.ego, ego(1))
        assert (await gone.get(5.0)).tick == 1 and (await kept.get(5.0)).tick == 1
        a.unsubscribe(gone)
        assert gone not in a._subs and kept in a._subs and gone._zsub is None
        b.publish(b.keys.ego, ego(2))
        assert (await kept.get(5.0)).tick == 2
        await asyncio.sleep(0.2)
        assert gone.received == 1 and gone.pending() == 0
        with pytest.raises(StopAsyncIteration):
            await gone.__anext__()


async def test_a_closed_recorder_leaves_no_subscription_behind(zenoh_settings):
    """A bench worker records one episode after another on one bus: once an episode's
    recorder is closed, the router routes that episode's topics to nobody."""
    from eamp.experiments.episode import TraceRecorder

    async with Bus(zenoh_settings, "runner") as bus, Bus(zenoh_settings, "world") as world:
        pub = world.session.declare_publisher(world.keys.tick)
        before = list(bus._subs)
        for full in (True, False):
            rec = TraceRecorder(bus, "ep", full=full)
            assert len(bus._subs) == len(before) + (8 if full else 1)
            # the full trace reads ticks
            await until(
                lambda full=full: pub.matching_status.matching == full, f"matching is {full}"
            )
            await rec.close()
            assert bus._subs == before
            await until(lambda: not pub.matching_status.matching, "no subscriber left")
        pub.undeclare()


async def test_a_service_waits_for_a_router_that_starts_after_it() -> None:
    """The join retries for ``join_timeout_s`` (a compose stack's router may start last); with
    no router at all it gives up with a message that says where it looked."""
    from shared.bus import BusUnavailableError
    from shared.router import open_router
    from shared.settings import ZenohSettings
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    nobody = ZenohSettings(connect=[endpoint], join_timeout_s=0.3)
    with pytest.raises(BusUnavailableError, match=f"connect=\\['{endpoint}'\\]"):
        await Bus(nobody).open()
    joining = asyncio.create_task(Bus(nobody.model_copy(update={"join_timeout_s": 60.0})).open())
    await asyncio.sleep(0.5)  # the service is retrying (no router yet)
    assert not joining.done()
    router = open_router([endpoint])
    try:
        bus = await asyncio.wait_for(joining, 60.0)
        await bus.close()
    finally:
        router.close()


def test_get_times_out_returns_what_arrives_and_ends_when_closed() -> None:
    """Subscription.get (no wait_for task): TimeoutError on time, the message that arrives
    while it waits, what is buffered at once (even with timeout 0 only when buffered), and
    StopAsyncIteration once closed; no session needed."""
    from shared.bus import Subscription
    from shared.codec import DropCounter

    async def main() -> None:
        loop = asyncio.get_running_loop()
        sub = Subscription(loop, "k", m.EgoState, DropCounter(), "queue", 8)
        t0 = loop.time()
        with pytest.raises(TimeoutError):
            await sub.get(timeout_s=0.05)
        assert loop.time() - t0 >= 0.05
        with pytest.raises(TimeoutError):
            await sub.get(timeout_s=0)
        loop.call_later(0.02, sub._deliver, ego(tick=3))
        assert (await sub.get(timeout_s=5.0)).tick == 3
        sub._deliver(ego(tick=4))
        assert (await sub.get(timeout_s=0)).tick == 4
        loop.call_later(0.02, sub.close)
        with pytest.raises(StopAsyncIteration):
            await sub.get(timeout_s=5.0)

    asyncio.run(main())
