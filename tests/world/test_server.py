"""A world that serves episodes on request, over real Zenoh: this test is the requester and
plays the controller's liveliness (it sends no commands, so the watchdog brakes each tick)."""

from __future__ import annotations

import asyncio

import pytest

from services.world.server import EpisodeServer
from services.world.settings import WorldSettings
from shared.bus import Bus, QueryError
from shared.messages import CameraRequest, EpisodeRequest, EpisodeStatus


def request(episode_id: str, **kw) -> EpisodeRequest:
    fields = dict(scenario="highway-brake", seed=2, time_limit_s=0.3) | kw
    return EpisodeRequest(sim_time_s=0.0, episode_id=episode_id, **fields)


async def ask(bus: Bus, req, timeout_s: float = 10.0) -> EpisodeStatus:
    """Query the server, retrying only while its queryable is not yet visible."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while True:
        try:
            return await bus.query(bus.keys.episode_query, req, EpisodeStatus, 2.0)
        except QueryError as exc:
            if "no queryable answered" not in str(exc) or loop.time() > end:
                raise
            await asyncio.sleep(0.1)


async def final_of(sub, episode_id: str, timeout_s: float = 20.0) -> EpisodeStatus:
    while True:
        st = await sub.get(timeout_s)
        if st.episode_id == episode_id and st.metrics is not None:
            return st


async def test_a_serving_world_runs_episodes_one_after_another(zenoh_settings, bus):
    base = WorldSettings(
        wait_for=["controller"],
        start_timeout_s=30.0,
        command_timeout_s=0.05,
        linger_s=30.0,  # the next request ends the linger, not this
        camera="off",
        zenoh=zenoh_settings,
    )
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        server = EpisodeServer(base, wbus)
        stop = asyncio.Event()
        task = asyncio.create_task(server.run(stop))
        ack = await ask(bus, request("a"))
        assert (ack.state, ack.reason, ack.episode_id, ack.seed) == ("running", "accepted", "a", 2)
        # episode a waits for the controller's token: a second request is refused, named
        with pytest.raises(QueryError, match="busy: episode 'a' is still running"):
            await ask(bus, request("b"))
        bus.put_raw(bus.keys.command, b"\x00not msgpack")  # counted in episode a only
        bus.declare_alive("controller")
        a = await final_of(status, "a")
        assert a.state == "timeout" and a.scenario == "highway-brake" and a.tick == 6
        assert a.metrics.watchdog_stops == 6 and "malformed=1" in a.reason
        # bad requests get an error reply that says what is wrong; the server goes on
        with pytest.raises(QueryError, match="unknown scenario 'nope'"):
            await ask(bus, request("x", scenario="nope"))
        with pytest.raises(QueryError, match=r"invalid eamp\.EpisodeRequest"):
            await ask(bus, CameraRequest(sim_time_s=0.0, ticks=[0]))
        # the same episode again in the same process: the same metrics, its own counters
        await ask(bus, request("b"))
        b = await final_of(status, "b")
        assert b.metrics == a.metrics and "malformed=0" in b.reason
        # another scenario and camera mode: what the request says, not what the last one did
        await ask(bus, request("c", scenario="logistics-easy", seed=1, camera="query"))
        c = await final_of(status, "c")
        assert (c.scenario, c.seed, c.tick) == ("logistics-easy", 1, 6)
        # two requests at once while c lingers: one starts, the other finds it running
        got = await asyncio.gather(
            ask(bus, request("d")), ask(bus, request("e")), return_exceptions=True
        )
        assert sorted(type(g).__name__ for g in got) == ["EpisodeStatus", "QueryError"]
        assert "busy: episode" in str(next(g for g in got if isinstance(g, QueryError)))
        stop.set()
        await asyncio.wait_for(task, 10.0)
        with pytest.raises(QueryError, match="the world is stopping"):
            await ask(bus, request("f"))
        # each episode's subscriptions went with it: none piles up in the long-lived session
        assert wbus._subs == []
    assert server.episodes == 4


async def test_a_world_error_in_an_episode_aborts_it_and_the_server_serves_the_next(
    zenoh_settings, bus, monkeypatch
):
    """A fault injected into the simulator's step (the one thing faked here): the requester
    gets an aborted final status that names the error, repeated, instead of waiting forever."""
    from services.world.sim import World

    real_step = World.step
    faulty = {"on": True}

    def step(self, *args, **kw):
        if faulty["on"] and self.tick == 3:
            raise RuntimeError("injected fault at tick 3")
        return real_step(self, *args, **kw)

    monkeypatch.setattr(World, "step", step)
    base = WorldSettings(
        wait_for=[], command_timeout_s=0.05, linger_s=30.0, camera="off", zenoh=zenoh_settings
    )
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    async with Bus(zenoh_settings, service="world") as wbus:
        server = EpisodeServer(base, wbus)
        stop = asyncio.Event()
        task = asyncio.create_task(server.run(stop))
        await ask(bus, request("bad"))
        bad = await final_of(status, "bad")
        assert bad.state == "aborted" and bad.tick == 3
        assert bad.reason == "world error: RuntimeError: injected fault at tick 3"
        assert bad.metrics is not None and bad.metrics.watchdog_stops == 3
        again = await final_of(status, "bad")  # repeated while it lingers, as any final
        assert (again.state, again.reason) == (bad.state, bad.reason)
        faulty["on"] = False
        await ask(bus, request("good"))  # ends the linger; a fresh world runs it
        good = await final_of(status, "good")
        assert good.state == "timeout" and good.tick == 6
        stop.set()
        await asyncio.wait_for(task, 10.0)
    assert server.episodes == 2
