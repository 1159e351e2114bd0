"""A world that runs episode after episode on request (``EAMP_WORLD_SERVE=true``).

One world process normally runs the one episode of its settings and exits. A bench worker
runs a hundred episodes in a row, and each new process paid about 0.85 s of start-up (Python,
imports, a bus session, the liveliness wait) during which its CPU did no episode work. This
server keeps one process and one session: the ``{ns}/world/episode`` queryable takes an
:class:`~shared.messages.EpisodeRequest`, builds a fresh :class:`WorldNode` (a new
:class:`World` from the scenario and seed, new counters and subscriptions), replies with the
episode's first status and runs it. Nothing of an episode outlives it except the bus session,
so an episode gives the same metrics as in its own process.

A request while an episode runs is refused with an error reply naming it; a request while
the last one lingers (repeating its final status) ends the linger and starts. Requests are
handled one at a time, and none is taken once the server is stopping.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from services.world.node import WorldNode
from services.world.scenarios import ScenarioError
from services.world.settings import WorldSettings
from services.world.sim import World
from shared.bus import Bus, QueryRefusedError
from shared.messages import EpisodeRequest, EpisodeStatus
from shared.runtime import log_event

log = logging.getLogger("eamp.world")


def episode_settings(base: WorldSettings, req: EpisodeRequest) -> WorldSettings:
    """The settings of one requested episode: the request's fields over the server's own."""
    update: dict[str, object] = {
        "scenario": req.scenario,
        "seed": req.seed,
        "mode": req.mode,
        "episode_id": req.episode_id,
    }
    if req.time_limit_s is not None:
        update["episode_time_limit_s"] = req.time_limit_s
    if req.camera is not None:
        update["camera"] = req.camera
    if req.wait_for is not None:
        update["wait_for"] = list(req.wait_for)
    return base.model_copy(update=update)


class EpisodeServer:
    """Serves ``{ns}/world/episode`` on ``bus``; one episode at a time."""

    def __init__(self, settings: WorldSettings, bus: Bus) -> None:
        self.settings = settings
        self.bus = bus
        self.node: WorldNode | None = None
        self.episodes = 0
        self._task: asyncio.Task[None] | None = None
        self._episode_stop = asyncio.Event()
        self._stopping = False
        # requests are handled one after another: two that both find the last episode
        # lingering must not both start one
        self._lock = asyncio.Lock()

    def declare(self) -> None:
        self.bus.serve(self.bus.keys.episode_query, EpisodeRequest, self._on_request)

    async def _on_request(self, req: EpisodeRequest) -> EpisodeStatus:
        async with self._lock:
            return await self._start(req)

    async def _start(self, req: EpisodeRequest) -> EpisodeStatus:
        if self._stopping:
            raise QueryRefusedError("the world is stopping")
        node, task = self.node, self._task
        if node is not None and task is not None and not task.done():
            if node.final is None:
                raise QueryRefusedError(f"busy: episode {node.episode_id!r} is still running")
            self._episode_stop.set()  # it is only lingering
            await task
            if self._stopping:
                raise QueryRefusedError("the world is stopping")
        settings = episode_settings(self.settings, req)
        try:
            world = World.from_scenario(settings.scenario, settings.seed)
        except ScenarioError as exc:
            raise QueryRefusedError(str(exc)) from None
        node = WorldNode(settings, self.bus, world)
        self.node = node
        self._episode_stop = asyncio.Event()
        self._task = asyncio.create_task(self._run(node, self._episode_stop))
        self.episodes += 1
        return node.status().model_copy(update={"reason": "accepted"})

    async def _run(self, node: WorldNode, stop: asyncio.Event) -> None:
        try:
            await node.run(stop)
        except Exception as exc:  # a bug must not leave the requester waiting for an end
            log.exception("episode %s failed", node.episode_id)
            try:
                status = node.status(metrics=True)
            except Exception:
                status = node.status()
            status = status.model_copy(
                update={"state": "aborted", "reason": f"world error: {type(exc).__name__}: {exc}"}
            )
            node.final = status
            with contextlib.suppress(Exception):
                self.bus.publish(self.bus.keys.episode, status)
                await node.linger(stop, status)  # repeated, as any final status is

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop``; then abort the episode that runs (its final status says so)."""
        self.declare()
        log_event(log, "serving episodes", key=self.bus.keys.episode_query)
        await stop.wait()
        self._stopping = True
        self._episode_stop.set()
        async with self._lock:  # a request being handled has started its episode or refused
            self._episode_stop.set()
            if self._task is not None:
                await self._task
        log_event(log, "served", episodes=self.episodes)


async def serve_episodes(settings: WorldSettings, bus: Bus, stop: asyncio.Event) -> None:
    """Service main of ``EAMP_WORLD_SERVE=true``: episodes on request until stopped."""
    await EpisodeServer(settings, bus).run(stop)
