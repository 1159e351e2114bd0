"""Bus wiring of the world: publish sensors and ticks, wait for commands, step, report.

No simulation logic lives here (that is :mod:`services.world.sim`); this module only follows
the LOCKSTEP / realtime protocol of docs/protocol.md:

- start: wait until the liveliness tokens of ``settings.wait_for`` are visible, publish the
  first ``EpisodeStatus(state="running")``, then the route with tick 0's sensors;
- tick k: publish camera frame, ego state, objects (all ``tick=k``), then ``WorldTick(k)``;
  the route again every ``route_period_s`` of sim time (before the tick's sensors). With
  ``camera="query"`` the frame is not rendered: the tick's scene is kept and the
  ``world/camera`` queryable renders the frames a participant asks for (the gate's clip ticks,
  the student's tick), which is most of a tick's rendering saved;
- lockstep: wait for ``ControlCommand(tick=k)``; a stale (other tick) or malformed (undecodable
  or non-finite) command is ignored and counted; on a wall-clock timeout the robot's watchdog
  brakes (speed 0, steering held) for that tick and the event is counted;
- realtime: step every 50 ms of wall time with the newest command (watchdog if none is fresher
  than ``realtime_watchdog_s``);
- end: ``EpisodeStatus`` with the final state and ``EpisodeMetrics`` (trigger events and
  decisions received on ``keys.trigger`` / ``keys.decision`` feed trigger delay, false triggers
  and strategy counts).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field

from services.world.metrics import gap_kind
from services.world.render import SceneState
from services.world.settings import WorldSettings
from services.world.sim import World
from shared.bus import AliveWatch, Bus, QueryRefusedError, Subscription
from shared.messages import (
    CameraFrame,
    CameraFrames,
    CameraRequest,
    ControlCommand,
    EpisodeStatus,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)
from shared.runtime import log_event

log = logging.getLogger("eamp.world")
REPEAT_FINAL_S = 0.1  # while lingering, the final status is published again this often
# lockstep: once the controller's liveliness token has gone (its process died), a tick waits
# only this long for a command, so a dead controller stops the robot in about the episode's
# sim time instead of command_timeout_s per tick; a restarted one declares it again
GONE_WAIT_S = 0.05


@dataclass
class Counters:
    commands: int = 0
    stale: int = 0
    malformed: int = 0
    watchdog: int = 0
    lockstep_gaps: int = 0  # lockstep commands solved without all of their tick's inputs
    gap_kinds: Counter[str] = field(default_factory=Counter)  # ticks per gap name
    foreign: int = 0  # commands of another episode, ignored
    # ticks driven by a command that a controller fallback made, by kind
    fallbacks: Counter[str] = field(default_factory=Counter)
    frames_served: int = 0  # camera mode query


class WorldNode:
    """One episode of ``world`` on ``bus``; counters are public for tests and logs."""

    def __init__(self, settings: WorldSettings, bus: Bus, world: World | None = None) -> None:
        self.settings = settings
        self.bus = bus
        self.keys = bus.keys
        self.world = world or World.from_scenario(settings.scenario, settings.seed)
        if settings.episode_time_limit_s is not None:
            sc = self.world.scenario.model_copy(
                update={"time_limit_s": settings.episode_time_limit_s}
            )
            self.world.scenario = sc
        self.episode_id = settings.episode_id or f"{self.world.scenario.name}-s{settings.seed}"
        self.counters = Counters()
        self.triggers: list[TriggerEvent] = []
        self.decisions: list[StrategyDecision] = []
        self.final: EpisodeStatus | None = None
        self._last_route_s = -math.inf
        # a world that serves many episodes shares one drop counter across them
        self._cmd_drops_seen = bus.drops.counts.get(self.keys.command, 0)
        self._scenes: OrderedDict[int, SceneState] = OrderedDict()  # camera mode query
        self._alive: AliveWatch | None = None  # liveliness of the services, when waited for
        self._was_gone = False

    # --- helpers ------------------------------------------------------------------------
    def status(self, metrics: bool = False) -> EpisodeStatus:
        """The episode's status now; with ``metrics``, the final one's metrics and counters."""
        w = self.world
        out = w.outcome
        c = self.counters
        reason = out.reason
        if metrics:
            reason = (
                f"{out.reason}; commands ok={c.commands} stale={c.stale} "
                f"malformed={c.malformed} watchdog={c.watchdog}; "
                f"road departures={len(w.road_departures)}"
            )
            if c.lockstep_gaps:  # only then: the reasons of exact episodes stay as they were
                reason += f"; lockstep gaps={c.lockstep_gaps}"
        return EpisodeStatus(
            sim_time_s=w.time_s,
            episode_id=self.episode_id,
            scenario=w.scenario.name,
            seed=w.seed,
            tick=w.tick,
            state=out.state,
            reason=reason,
            metrics=w.metrics(
                self.triggers,
                self.decisions,
                c.watchdog,
                c.lockstep_gaps,
                c.fallbacks,
                c.gap_kinds,
            )
            if metrics
            else None,
            ego=w.ego_state() if metrics else None,
        )

    def _publish_tick(self) -> None:
        w, k, s = self.world, self.keys, self.settings
        if w.time_s - self._last_route_s >= s.route_period_s - 1e-9:
            self.bus.publish(k.route, w.route())
            self._last_route_s = w.time_s
        # rendering has no effect on the simulation (own RNG, no state)
        if s.camera == "stream":
            self.bus.publish(k.camera, self._frame(None))
        elif s.camera == "query":  # kept; rendered only if somebody asks (_serve_camera)
            self._scenes[w.tick] = w.camera_scene()
            while len(self._scenes) > s.camera_history_ticks:
                self._scenes.popitem(last=False)
        self.bus.publish(k.ego, w.ego_state())
        self.bus.publish(k.objects, w.perceive())
        self.bus.publish(
            k.tick,
            WorldTick(
                sim_time_s=w.time_s,
                tick=w.tick,
                dt_s=w.dt_s,
                mode=s.mode,
                episode_id=self.episode_id,
                camera=s.camera,
            ),
        )

    def _frame(self, scene: SceneState | None) -> CameraFrame:
        s = self.settings
        return self.world.camera_frame(s.camera_width, s.camera_height, s.jpeg_quality, scene)

    async def _serve_camera(self, req: CameraRequest) -> CameraFrames:
        """The frames of the requested ticks still kept, oldest first (camera mode query).

        A request for another episode is refused: its ticks are not this world's."""
        if req.episode_id and req.episode_id != self.episode_id:
            raise QueryRefusedError(
                f"episode {req.episode_id!r} requested, this world runs {self.episode_id!r}"
            )
        frames = [self._frame(self._scenes[t]) for t in sorted(set(req.ticks)) if t in self._scenes]
        self.counters.frames_served += len(frames)
        return CameraFrames(sim_time_s=self.world.time_s, episode_id=self.episode_id, frames=frames)

    async def _drain(self, trig: Subscription, dec: Subscription) -> None:
        # __anext__ returns at once while messages are pending (no wait)
        while trig.pending():
            self.triggers.append(await trig.__anext__())
        while dec.pending():
            self.decisions.append(await dec.__anext__())

    def _count_drops(self) -> None:
        n = self.bus.drops.counts.get(self.keys.command, 0)
        if n > self._cmd_drops_seen:
            self.counters.malformed += n - self._cmd_drops_seen
            self._cmd_drops_seen = n

    def _valid(self, cmd: ControlCommand) -> bool:
        if not (math.isfinite(cmd.speed_mps) and math.isfinite(cmd.steer_rad)):
            self.counters.malformed += 1
            log_event(log, "malformed command ignored", tick=cmd.tick, reason="non-finite")
            return False
        return True

    def _count(self, cmd: ControlCommand) -> None:
        """A command about to drive this tick."""
        self.counters.commands += 1
        if cmd.fallback is not None:
            self.counters.fallbacks[cmd.fallback] += 1

    def _watchdog(self) -> None:
        e = self.world.ego_state()
        log_event(log, "watchdog brake", tick=self.world.tick, sim_time_s=self.world.time_s)
        self.world.step(0.0, e.steer_rad)
        self.counters.watchdog += 1  # a brake applied (a step that failed is not one)

    async def _wait_for_services(self, stop: asyncio.Event) -> bool:
        want = set(self.settings.wait_for)
        if not want:
            return True
        deadline = time.monotonic() + self.settings.start_timeout_s
        seen: set[str] = set()
        while not stop.is_set():
            seen = await self.bus.alive_services(timeout_s=0.5)
            if want <= seen:
                return True
            if time.monotonic() >= deadline:
                break
            await asyncio.sleep(0.1)
        if stop.is_set():  # stopped on purpose while waiting: no timeout, and no episode
            log_event(log, "stopped before the episode started", waiting_for=sorted(want - seen))
            return False
        log_event(log, "start timeout", waiting_for=sorted(want - seen), seen=sorted(seen))
        return self.settings.start_anyway

    # --- main loop ----------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> EpisodeStatus:
        bus, k = self.bus, self.keys
        cmds = bus.subscribe(k.command, ControlCommand, "queue")
        trig = bus.subscribe(k.trigger, TriggerEvent, "queue")
        dec = bus.subscribe(k.decision, StrategyDecision, "queue")
        camera = None
        if self.settings.camera == "query":
            camera = bus.serve(k.camera_query, CameraRequest, self._serve_camera)
        if "controller" in self.settings.wait_for:
            self._alive = bus.watch_alive()
        try:
            return await self._run(stop, cmds, trig, dec)
        finally:  # a world that serves episodes must not keep hearing this one's topics
            for sub in (cmds, trig, dec):
                bus.unsubscribe(sub)
            if camera is not None:
                bus.unserve(camera)
            if self._alive is not None:
                bus.unwatch(self._alive)

    async def _run(self, stop, cmds, trig, dec) -> EpisodeStatus:
        bus, k = self.bus, self.keys
        if not await self._wait_for_services(stop):
            why = "stopped before tick 0" if stop.is_set() else "start timeout: services not alive"
            status = self.status().model_copy(update={"state": "aborted", "reason": why})
            bus.publish(k.episode, status)
            self.final = status
            return status
        log_event(
            log,
            "episode start",
            episode_id=self.episode_id,
            mode=self.settings.mode,
            scenario=self.world.scenario.name,
            seed=self.world.seed,
        )
        bus.publish(k.episode, self.status())
        if self.settings.mode == "lockstep":
            await self._lockstep(stop, cmds, trig, dec)
        else:
            await self._realtime(stop, cmds, trig, dec)
        await self._drain(trig, dec)
        self._count_drops()
        status = self.status(metrics=True)
        if not self.world.done:  # stopped from outside before the episode ended
            rest = status.reason.lstrip("; ")  # the counters (the episode has no outcome)
            why = f"stopped at t={self.world.time_s:.2f}s" + (f"; {rest}" if rest else "")
            status = status.model_copy(update={"state": "aborted", "reason": why})
        bus.publish(k.episode, status)
        self.final = status
        log_event(
            log,
            "episode end",
            state=status.state,
            reason=status.reason,
            metrics=status.metrics.model_dump() if status.metrics else None,
            camera=self.settings.camera,
            frames_served=self.counters.frames_served,
        )
        await self.linger(stop, status)
        return status

    async def linger(self, stop: asyncio.Event, status: EpisodeStatus) -> None:
        """Stay up ``linger_s`` and repeat the final status every ``REPEAT_FINAL_S``: once in
        ~240 bench episodes the single final put never reached the runner under load (root
        cause not found); a listener takes the first copy and ignores the rest."""
        loop = asyncio.get_running_loop()
        end = loop.time() + self.settings.linger_s
        while not stop.is_set() and (left := end - loop.time()) > 0:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), min(REPEAT_FINAL_S, left))
            if not stop.is_set() and loop.time() < end:
                self.bus.publish(self.keys.episode, status)

    def _foreign(self, cmd: ControlCommand) -> bool:
        """A command of another episode (a serving world's last one, late): not this
        episode's business, so neither stepped on nor counted as stale; only logged."""
        if not cmd.episode_id or cmd.episode_id == self.episode_id:
            return False
        self.counters.foreign += 1
        log_event(
            log, "command of another episode ignored", episode_id=cmd.episode_id, tick=cmd.tick
        )
        return True

    def _controller_gone(self) -> bool:
        """The controller's token was up and is gone now (never when the world was not told
        to wait for a controller: then it cannot know who commands it)."""
        gone = self._alive is not None and self._alive.gone("controller")
        if gone != self._was_gone:
            self._was_gone = gone
            log_event(log, "controller gone" if gone else "controller back", tick=self.world.tick)
        return gone

    async def _lockstep(self, stop, cmds, trig, dec) -> None:
        w = self.world
        while not w.done and not stop.is_set():
            # decided before the tick goes out: a controller whose token appears after this
            # publish may have subscribed after it too, and must not cost a full timeout (one
            # that did get it but answers after 0.05 s has that tick braked: the safe side)
            wait_s = GONE_WAIT_S if self._controller_gone() else self.settings.command_timeout_s
            self._publish_tick()
            k = w.tick
            deadline = time.monotonic() + wait_s
            cmd: ControlCommand | None = None
            while cmd is None:
                left = deadline - time.monotonic()
                if left <= 0 or stop.is_set():
                    break
                try:
                    got = await cmds.get(timeout_s=min(left, 0.25))
                except TimeoutError:
                    self._count_drops()
                    if self._controller_gone():
                        break  # brake now: nobody is left to command this tick
                    continue
                self._count_drops()
                if self._foreign(got):
                    continue
                if got.tick != k:
                    self.counters.stale += 1
                    log_event(log, "stale command ignored", tick=got.tick, expected=k)
                    continue
                if self._valid(got):
                    cmd = got
            await self._drain(trig, dec)
            if stop.is_set():
                break
            if cmd is None:
                self._watchdog()
            else:
                self._count(cmd)
                self.counters.lockstep_gaps += bool(cmd.lockstep_gaps)
                self.counters.gap_kinds.update({gap_kind(g) for g in cmd.lockstep_gaps})
                w.step(cmd.speed_mps, cmd.steer_rad)
            await asyncio.sleep(0)

    async def _realtime(self, stop, cmds, trig, dec) -> None:
        w = self.world
        period = w.dt_s
        nxt = time.monotonic()
        last: ControlCommand | None = None
        last_wall = -math.inf
        while not w.done and not stop.is_set():
            self._publish_tick()
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            while cmds.pending():
                got = await cmds.__anext__()
                if self._foreign(got):
                    continue
                if last is not None and got.tick < last.tick:
                    self.counters.stale += 1
                    continue
                if self._valid(got):
                    last, last_wall = got, time.monotonic()
            self._count_drops()
            await self._drain(trig, dec)
            if last is None or time.monotonic() - last_wall > self.settings.realtime_watchdog_s:
                self._watchdog()
            else:
                self._count(last)
                w.step(last.speed_mps, last.steer_rad)


async def run_world(settings: WorldSettings, bus: Bus, stop: asyncio.Event) -> EpisodeStatus:
    """Service main: one episode, then return (the process exits)."""
    return await WorldNode(settings, bus).run(stop)
