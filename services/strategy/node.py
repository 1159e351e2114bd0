"""Zenoh wiring of the strategy service: trigger edges in, StrategyDecision + lockstep acks out,
and the ``strategy/query`` queryable. Decisions come from the same engine as REST.

Lockstep (see the team protocol): on the trigger's ack for tick k, wait until all the trigger
events it counted have arrived, apply them to the :class:`EdgeTracker`, answer every edge that is
due at tick k's sim time with tick k's frame and ego state, then ack tick k with the number of
decisions published this episode. Realtime: an edge is answered when its event arrives, with the
newest frame and ego state. When the world's ticks say ``camera="query"`` no frame is streamed:
the frame of the tick an edge is answered at is asked for on the world's camera queryable.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from services.strategy.backends import BackendNotLoadedError, StrategyInput, UnknownBackendError
from services.strategy.config import StrategySettings
from services.strategy.edges import EPS_S, Edge, EdgeTracker
from services.strategy.engine import AnswerFailedError, Outcome, StrategyEngine
from services.strategy.images import ImageError, SizeLimits, check_clip, decode_frame
from shared.bus import Bus, QueryError, QueryRefusedError
from shared.messages import (
    CameraFrame,
    CameraFrames,
    CameraRequest,
    EgoState,
    LockstepAck,
    ObjectList,
    StrategyDecision,
    StrategyQuery,
    TriggerEvent,
    WorldTick,
)
from shared.runtime import log_event, log_tick_failure

log = logging.getLogger("eamp.strategy.node")
KEEP_TICKS = 256


def _decision(
    out: Outcome, sim_time_s: float, trigger_eval_id: int | None = None
) -> StrategyDecision:
    """The wire message of one engine outcome, stamped with its input's sim time."""
    a = out.answer
    return StrategyDecision(
        sim_time_s=sim_time_s,
        strategy=a.strategy,
        confidence=a.confidence,
        rationale=a.rationale,
        backend=out.backend,
        model=a.model,
        latency_ms=out.latency_ms,
        trigger_eval_id=trigger_eval_id,
        fallback=out.fallback,
    )


class StrategyNode:
    def __init__(self, bus: Bus, engine: StrategyEngine, settings: StrategySettings) -> None:
        self.bus = bus
        self.engine = engine
        self.settings = settings
        self.keys = bus.keys
        self.limits = SizeLimits(settings.image_min_px, settings.image_max_px)
        self.tracker = EdgeTracker(
            requery_s=settings.requery_s, on_kind_change=settings.requery_on_kind
        )
        self.frames: OrderedDict[int, CameraFrame] = OrderedDict()
        self.egos: OrderedDict[int, EgoState] = OrderedDict()
        self.objects: OrderedDict[int, ObjectList] = OrderedDict()
        self.tick_times: OrderedDict[int, float] = OrderedDict()
        self.world_mode: str | None = None
        self.camera = "stream"  # the newest tick's camera mode and episode
        self.world_episode = ""
        self.frames_queried = 0
        self.camera_query_errors = 0
        self._queried: set[int] = set()  # ticks whose frame was asked for (not streamed)
        self.unfed: list[TriggerEvent] = []  # arrived, not yet given to the tracker
        self.received = 0  # trigger events received this episode
        # trigger events that arrived but did not decode: all of them, and how many had when
        # the last ack was handled (a new episode's own are those after it: they can come
        # before its first ack)
        self.lost_events_total = 0
        self._lost_at_ack = 0
        self._lost_base = 0
        self._lost: set[str] = set()  # tick inputs that did not decode since the last ack
        self.published = 0  # decisions this episode
        self.skipped = 0  # edges that could not be answered
        self.superseded = 0  # realtime: edges a newer one replaced while the backend was busy
        self.dropped_at_restart = 0  # realtime: edges and events of an episode that ended
        self._last_end_s: float | None = None  # realtime: sim time the last episode reached
        self.episode_id: str | None = None
        self.last_ack_tick: int | None = None
        self.dt_s = 0.05
        self._changed = asyncio.Event()  # set on every input; waiters re-check
        self._realtime_q: asyncio.Queue[Edge] = asyncio.Queue()

    # --- helpers -------------------------------------------------------------------------
    @property
    def realtime(self) -> bool:
        if self.settings.mode != "auto":
            return self.settings.mode == "realtime"
        return self.world_mode == "realtime"

    async def _wait(self, pred: Callable[[], bool], what: str, gaps: list[str]) -> bool:
        """Wait (lockstep) until ``pred``; on giving up, log and add ``what`` to ``gaps``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.settings.wait_timeout_s
        while not pred():
            remaining = deadline - loop.time()
            if remaining <= 0:
                log.warning("lockstep tick %s: gave up waiting for %s", self.last_ack_tick, what)
                gaps.append(what)
                return False
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), remaining)
        return True

    @staticmethod
    def _keep(store: OrderedDict, tick: int, value: Any) -> None:
        store[tick] = value
        while len(store) > KEEP_TICKS:
            store.popitem(last=False)

    def _input(self, key: str, sink: Callable[[Any], None]) -> Callable[[Any], None]:
        """A bus callback: store the message (kept as decoded by the bus; the JPEG of a
        frame is decoded only when an edge is answered with it), wake the waiters."""

        def on_message(msg: Any) -> None:
            try:
                sink(msg)
            except Exception:  # one bad message must not silence this input for good
                log.exception("input on %s not recorded", key)
            self._changed.set()

        return on_message

    def _lost_input(self, what: str) -> Callable[[str, bytes], None]:
        """A payload that did not decode: a lockstep wait for it would only run out."""

        def on_drop(_key: str, _payload: bytes) -> None:
            if what == "events":
                if not self.realtime:
                    self.lost_events_total += 1
            else:
                self._lost.add(what)
            self._changed.set()

        return on_drop

    # --- inputs --------------------------------------------------------------------------
    def _on_tick(self, t: WorldTick) -> None:
        self.world_mode = t.mode
        if self.realtime and self._world_restarted(t):
            # lockstep does this at the first ack of an episode; realtime has no acks
            log_event(log, "new episode", episode_id=t.episode_id, previous=self.world_episode)
            self._last_end_s = self._newest_tick_s() if self.tick_times else None
            self._forget_after(t.tick)
            self.tracker.reset()
            while not self._realtime_q.empty():  # edges of the last episode: never answered
                self._realtime_q.get_nowait()
                self.dropped_at_restart += 1
        self._keep(self.tick_times, t.tick, t.sim_time_s)
        self.camera = t.camera
        self.world_episode = t.episode_id
        self.dt_s = t.dt_s

    def _on_event(self, ev: TriggerEvent) -> None:
        if self.realtime:  # react on arrival; nothing is counted, nothing kept
            if self._from_last_episode(ev):
                self.dropped_at_restart += 1
                return
            self._observe([ev])
            for edge in self.tracker.take_all():  # (pending would otherwise grow forever)
                self._realtime_q.put_nowait(edge)
            return
        self.unfed.append(ev)
        self.received += 1

    def _observe(self, events: list[TriggerEvent]) -> None:
        before = self.tracker.restarts
        self.tracker.observe(events)
        if self.tracker.restarts != before:
            log.warning(
                "trigger restarted: its evaluations count from 0 again (episode %s)",
                self.episode_id or self.world_episode,  # (lockstep acks set the first)
                extra={"fields": {"restarts": self.tracker.restarts}},
            )

    def _is_new_episode(self, ack: LockstepAck) -> bool:
        if self.last_ack_tick is None or ack.episode_id != self.episode_id:
            return True
        return ack.tick <= self.last_ack_tick  # the world restarted without a new id

    def _new_episode(self, ack: LockstepAck) -> None:
        log_event(log, "new episode", episode_id=ack.episode_id, previous=self.episode_id)
        self.episode_id = ack.episode_id
        # keep only arrivals that can belong to the new episode: not yet handled, and not
        # later in sim time than the tick that starts it
        start_s = ack.sim_time_s + EPS_S
        self.unfed = [e for e in self.unfed if e.sim_time_s <= start_s]
        self.received = len(self.unfed)
        self._lost_base = self._lost_at_ack  # (tick inputs lost before this ack are its own)
        self._forget_after(ack.tick)
        self.published = 0
        self.tracker.reset()

    def _newest_tick(self) -> int:
        """The last tick a WorldTick announced (``tick_times`` is kept in arrival order)."""
        return next(reversed(self.tick_times))

    def _newest_tick_s(self) -> float:
        return self.tick_times[self._newest_tick()]

    def _from_last_episode(self, ev: TriggerEvent) -> bool:
        """Realtime, after a restart: an event later than every tick of the new episode (but
        not than the last one's end) was computed in the last episode and arrived late. The
        trigger numbers each episode's events from 0, so it would pass as a new one."""
        if self._last_end_s is None or not self.tick_times:
            return False
        newest = self._newest_tick_s()
        if newest >= self._last_end_s:
            self._last_end_s = None  # the new episode is past the old one's end
            return False
        return ev.sim_time_s > newest + 2 * self.dt_s

    def _world_restarted(self, t: WorldTick) -> bool:
        if self.world_episode and t.episode_id != self.world_episode:
            return True
        return bool(self.tick_times) and t.tick < self._newest_tick()

    def _forget_after(self, tick: int) -> None:
        """Drop what a previous episode left: inputs of later ticks (their frames would be
        taken as the newest) and every frame asked for in it."""
        for store in (self.frames, self.egos, self.objects, self.tick_times):
            for t in [t for t in store if t > tick]:
                del store[t]
        for t in self._queried:  # asked for in the last episode: never this one's (streamed
            self.frames.pop(t, None)  # frames of this episode arrive before its ack)
        self._queried.clear()

    def _of_tick(self, k: int, now_s: float) -> dict[str, Any]:
        """Tick k's frame, ego state and objects that arrived with tick k's sim time (one
        with another is a leftover of another episode), by name."""
        stores = {"frame": self.frames, "ego": self.egos, "objects": self.objects}
        got = {name: store.get(k) for name, store in stores.items()}
        return {
            n: m
            for n, m in got.items()
            if m is not None and abs(m.sim_time_s - now_s) <= 0.5 * self.dt_s
        }

    def _tick_inputs(self, k: int, now_s: float) -> tuple[CameraFrame, EgoState] | None:
        """Tick k's frame and ego state (and objects), if all arrived with tick k's sim time."""
        got = self._of_tick(k, now_s)
        return (got["frame"], got["ego"]) if len(got) == 3 else None

    def _tick_pending(self, k: int, now_s: float) -> list[str]:
        """Tick k's inputs that have neither come (with tick k's sim time) nor been lost."""
        got = self._of_tick(k, now_s)
        return [n for n in ("frame", "ego", "objects") if n not in got and n not in self._lost]

    def _objects_for(self, tick: int) -> ObjectList | None:
        """The object list of ``tick`` (the student's state input), else the newest before
        it (realtime: objects may trail the ego state), None if none came."""
        got = self.objects.get(tick)
        if got is None:
            older = [k for k in self.objects if k <= tick]
            got = self.objects[max(older)] if older else None
        return got

    async def _fetch_frame(self, tick: int, sim_time_s: float, episode: str | None = None) -> bool:
        """Camera mode query: ask the world for tick ``tick``'s frame (it is answered from
        the scene the world kept, so it is the frame a streamed camera gives). False when
        it could not be had (counted): then nothing is waited for."""
        if self.camera != "query" or tick in self.frames:
            return True
        ep = self.world_episode if episode is None else episode
        req = CameraRequest(sim_time_s=sim_time_s, ticks=[tick], episode_id=ep)
        try:
            got = await self.bus.query(
                self.keys.camera_query, req, CameraFrames, self.settings.wait_timeout_s
            )
            if got.episode_id != ep or tick not in {f.tick for f in got.frames}:
                raise QueryError(f"the reply of episode {got.episode_id!r} has no tick {tick}")
        except Exception as exc:  # QueryError, or the session closing: never fatal
            self.camera_query_errors += 1
            log.error("camera frame of tick %d not had: %s", tick, exc)
            return False
        if episode is None and self.world_episode != ep:  # realtime: the world restarted
            return False  # meanwhile; this frame would pass for the newest of the new one
        for f in got.frames:
            self._keep(self.frames, f.tick, f)
            self._queried.add(f.tick)
            self.frames_queried += 1
        return True

    # --- answering -----------------------------------------------------------------------
    def _inputs_at(self, tick: int | None) -> tuple[CameraFrame, EgoState] | None:
        frames = [k for k in self.frames if tick is None or k <= tick]
        egos = [k for k in self.egos if tick is None or k <= tick]
        if not frames or not egos:
            return None
        return self.frames[max(frames)], self.egos[max(egos)]

    async def _answer(
        self, edge: Edge, frame: CameraFrame, ego: EgoState, sim_time_s: float
    ) -> bool:
        """Answer ``edge`` and publish the decision; False if it could not be answered."""
        try:
            image = decode_frame(frame, "camera frame", self.limits)
        except ImageError as exc:
            self.skipped += 1
            self.engine.metrics.rejected.labels(source="bus", reason="image").inc()
            log.error("edge %d not answered: %s", edge.eval_id, exc)
            return False
        inp = StrategyInput(
            image=image, ego=ego, description=edge.description, objects=self._objects_for(ego.tick)
        )
        await self.engine.wait_started()
        try:
            out = await self.engine.decide(inp, source="bus")
        except (BackendNotLoadedError, AnswerFailedError, UnknownBackendError) as exc:
            self.skipped += 1
            log.error("edge %d not answered: %s", edge.eval_id, exc)
            return False
        a = out.answer
        decision = _decision(out, sim_time_s, trigger_eval_id=edge.eval_id)
        self.bus.publish(self.keys.decision, decision)
        self.published += 1
        self.engine.metrics.decisions.inc()
        log_event(
            log,
            "decision",
            strategy=a.strategy.value,
            backend=out.backend,
            eval_id=edge.eval_id,
            edge=edge.reason,
            sim_time_s=sim_time_s,
            latency_ms=out.latency_ms,
        )
        return True

    async def _lockstep(self, ack: LockstepAck) -> None:
        if self._is_new_episode(ack):
            self._new_episode(ack)
        self.last_ack_tick = ack.tick
        gaps: list[str] = []  # what this tick goes on without (empty: exact)
        try:
            now_s = await self._answer_due(ack, gaps)
        except Exception:  # ack anyway: the controller must not wait out a lost tick
            log_tick_failure(
                log, "lockstep tick %d failed; acking it with what was published", ack.tick
            )
            now_s = ack.sim_time_s
            gaps.append("error")
        self.bus.publish(
            self.keys.lockstep("strategy"),
            LockstepAck(
                sim_time_s=now_s,
                service="strategy",
                tick=ack.tick,
                published=self.published,
                episode_id=ack.episode_id,
                gaps=list(dict.fromkeys(gaps)),  # each once, in order
            ),
        )

    async def _answer_due(self, ack: LockstepAck, gaps: list[str]) -> float:
        """Feed the trigger events ``ack`` counted, answer the edges due; tick k's sim time.
        What the tick had to go without is appended to ``gaps``."""
        try:
            return await self._answer_tick(ack, gaps)
        finally:
            self._lost.clear()  # tick k+1's inputs come after this ack
            self._lost_at_ack = self.lost_events_total

    @property
    def lost_events(self) -> int:
        """Trigger events of this episode that arrived but did not decode."""
        return self.lost_events_total - self._lost_base

    async def _answer_tick(self, ack: LockstepAck, gaps: list[str]) -> float:
        k = ack.tick
        # a counted event that did not decode will never come: it is not waited for
        await self._wait(
            lambda: self.received + self.lost_events >= ack.published, "trigger events", gaps
        )
        if self.lost_events and self.received < ack.published:
            gaps.append(f"trigger:lost:{min(self.lost_events, ack.published - self.received)}")
        new, self.unfed = self.unfed, []
        self._observe(new)
        await self._wait(lambda: k in self.tick_times, "tick", gaps)
        now_s = self.tick_times.get(k, ack.sim_time_s)
        due = self.tracker.due(now_s)
        if due and not await self._fetch_frame(k, now_s, ack.episode_id):
            gaps.append("camera")
        elif due:
            await self._wait(lambda: not self._tick_pending(k, now_s), "frame/ego/objects", gaps)
            if self._tick_inputs(k, now_s) is None and self._lost:  # the newest older ones
                gaps += [f"{n}:lost" for n in ("frame", "ego", "objects") if n in self._lost]
        if due:
            got = self._tick_inputs(k, now_s) or self._inputs_at(k)
            for edge in due:
                if got is None:
                    gaps.append("edge inputs")
                    self.skipped += 1
                    log.error("edge %d not answered: no frame/ego up to tick %d", edge.eval_id, k)
                    continue
                if not await self._answer(edge, got[0], got[1], now_s):
                    gaps.append("answer")
        return now_s

    async def _lockstep_loop(self, sub) -> None:
        async for ack in sub:
            if self.realtime:
                continue
            try:
                await self._lockstep(ack)
            except Exception:  # one bad tick must not stop the barrier chain
                log_tick_failure(log, "lockstep tick %d failed", ack.tick)

    async def _realtime_loop(self) -> None:
        while True:
            edge = await self._realtime_q.get()
            while not self._realtime_q.empty():  # a slow backend answers the newest edge only
                edge = self._realtime_q.get_nowait()
                self.superseded += 1
            if self.tick_times:  # camera mode query: the newest tick's frame
                newest = self._newest_tick()
                if not await self._fetch_frame(newest, self.tick_times[newest]):
                    # the newest frame we hold may be seconds old: not answered with it
                    self.skipped += 1
                    log.error("edge %d not answered: no frame of tick %d", edge.eval_id, newest)
                    continue
            got = self._inputs_at(None)
            if got is None:
                self.skipped += 1
                log.error("edge %d not answered: no frame/ego received yet", edge.eval_id)
                continue
            frame, ego = got
            try:
                await self._answer(edge, frame, ego, max(frame.sim_time_s, ego.sim_time_s))
            except Exception:
                log_tick_failure(log, "realtime edge %d failed", edge.eval_id)

    async def _query(self, q: StrategyQuery) -> StrategyDecision:
        rejected = self.engine.metrics.rejected
        try:
            image = decode_frame(q.image, "image", self.limits)
            clip = tuple(decode_frame(f, f"clip[{i}]", self.limits) for i, f in enumerate(q.clip))
            check_clip(image, clip, "clip")  # as REST does: one camera's frames
        except ImageError as exc:  # the querier's fault: a refusal, not a server failure
            rejected.labels(source="query", reason="image").inc()
            raise QueryRefusedError(f"ImageError: {exc}") from None
        inp = StrategyInput(
            image=image, ego=q.ego, clip=clip, description=q.description, objects=q.objects
        )
        try:
            out = await self.engine.decide(inp, backend=q.backend, source="query")
        except (UnknownBackendError, BackendNotLoadedError) as exc:
            if q.backend is None:  # the service's own backend: its fault, not the querier's
                raise
            rejected.labels(source="query", reason="backend").inc()
            raise QueryRefusedError(f"{type(exc).__name__}: {exc}") from None
        return _decision(out, q.sim_time_s)

    # --- entry ---------------------------------------------------------------------------
    def start(self) -> list[asyncio.Task]:
        """Declare subscriptions and the queryable now; return the worker tasks."""
        b, k = self.bus, self.keys
        self.engine.metrics.bus_dropped.source = b.drops.by_topic
        inputs: list[tuple[str, type, Callable[[Any], None]]] = [
            (k.camera, CameraFrame, lambda f: self._keep(self.frames, f.tick, f)),
            (k.ego, EgoState, lambda e: self._keep(self.egos, e.tick, e)),
            (k.objects, ObjectList, lambda o: self._keep(self.objects, o.tick, o)),
            (k.tick, WorldTick, self._on_tick),
            (k.trigger, TriggerEvent, self._on_event),
        ]
        lost = {k.camera: "frame", k.ego: "ego", k.objects: "objects", k.trigger: "events"}
        for key, model, sink in inputs:  # stored straight from the bus callback (no task)
            on_drop = self._lost_input(lost[key]) if key in lost else None
            b.subscribe(key, model, "queue", callback=self._input(key, sink), on_drop=on_drop)
        acks = b.subscribe(k.lockstep("trigger"), LockstepAck, "queue")
        b.serve(k.strategy_query, StrategyQuery, self._query)
        tasks = [asyncio.create_task(self._lockstep_loop(acks))]
        tasks.append(asyncio.create_task(self._realtime_loop()))
        return tasks

    async def run(self, stop: asyncio.Event) -> None:
        tasks = self.start()
        try:
            await stop.wait()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            log_event(  # the edges the log's decisions do not show (bus drops: "stopped")
                log,
                "strategy stats",
                skipped=self.skipped,
                superseded=self.superseded,
                frames_queried=self.frames_queried,
                camera_query_errors=self.camera_query_errors,
            )
