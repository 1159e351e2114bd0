"""Bus wiring of the trigger service (LOCKSTEP and realtime); the logic is in engine.py.

Lockstep, on ``WorldTick`` k: wait (up to ``lockstep_wait_s`` wall seconds) for the camera
frame, ego state and objects of tick k, let the engine evaluate if k is an evaluation tick, publish
the TriggerEvent(s), then ``LockstepAck(service="trigger", tick=k, published=<events this
episode>)``. Realtime: no waiting, only the newest tick is handled, on the newest data.
A frame that fails to decode is dropped and counted in ``bus.drops`` like any malformed
payload; the node goes on with the frames it has. A tick's input that arrived but did not
decode is not waited for (it will never come): the ack's gaps say ``frame:lost``.

Cost per tick (lockstep runs ~1000 ticks an episode): inputs are stored straight from the
bus callbacks; a JPEG is decoded only when an evaluation's clip uses it (about 9 of every 20
frames at 3 Hz with stride 3); a policy that never looks at pixels (none, periodic,
confidence) does not subscribe to the camera and waits only for the objects. When the tick
says ``camera="query"`` nothing is streamed: the frames of an evaluation's clip are asked
for on the world's camera queryable (about 3 of every 7 ticks).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import logging
from collections import Counter
from collections.abc import Callable
from typing import Any

from services.trigger.clip import Frame, FrameError, decode_frame
from services.trigger.engine import TriggerEngine, reports_gate_failure
from services.trigger.policies import Policy, build_policy
from services.trigger.settings import TriggerSettings
from shared.bus import Bus, QueryError, Subscription
from shared.messages import (
    GAP_GATE_ERROR,
    GAP_POLICY_ERROR,
    CameraFrame,
    CameraFrames,
    CameraRequest,
    EgoState,
    LockstepAck,
    ObjectList,
    WorldTick,
)
from shared.runtime import log_event, log_tick_failure

log = logging.getLogger("eamp.trigger")


class TriggerNode:
    def __init__(self, bus: Bus, settings: TriggerSettings, policy: Policy) -> None:
        self.bus = bus
        self.settings = settings
        self.engine = TriggerEngine(
            policy, settings.latency_profile(), settings.rate_hz, settings.clip_stride_ticks
        )
        self.stats: Counter[str] = Counter()
        self._frames: dict[int, Frame] = {}
        self._objects: dict[int, ObjectList] = {}
        self._egos: dict[int, EgoState] = {}
        self._changed = asyncio.Event()
        self._last_tick: int | None = None
        self._episode: str | None = None
        # inputs that arrived but did not decode since the last tick's inputs were in: in
        # lockstep the world sends tick k's only after every ack of tick k-1, so they are k's
        self._lost: set[str] = set()
        self._policy_errors_logged = False  # its traceback: once per episode
        self.ready = asyncio.Event()  # set once the subscriptions are declared

    # --- inputs (bus callbacks on the event loop) ---------------------------------------
    def _input(self, key: str, put: Callable[[Any], None]) -> Callable[[Any], None]:
        def on_message(msg: Any) -> None:
            try:
                put(msg)
            except Exception:  # one bad message must not silence this input for good
                self.stats["input_errors"] += 1
                log.exception("input on %s not recorded", key)
            self._changed.set()

        return on_message

    def _drop(self, key: str) -> Callable[[str, bytes], None]:
        name = {self.bus.keys.camera: "frame", self.bus.keys.objects: "objects"}.get(key, "ego")

        def on_drop(_key: str, _payload: bytes) -> None:
            self._lost.add(name)
            self._changed.set()

        return on_drop

    def _put_frame(self, msg: CameraFrame) -> None:
        # header checked now, pixels decoded only if a clip uses the frame (_decode_clip)
        try:
            self._frames[msg.tick] = decode_frame(msg, lazy=True)
        except FrameError as exc:
            self._bad_frame(exc)
            self._lost.add("frame")

    def _bad_frame(self, exc: FrameError) -> None:
        self.stats["frame_errors"] += 1
        self.bus.drops.drop(self.bus.keys.camera, str(exc))

    def _decode_clip(self, k: int, sim_time_s: float) -> None:
        """Decode the frames the evaluation at tick k will see, if k is an evaluation tick.

        A frame whose body does not decode is dropped and counted, and the clip is rebuilt
        without it (the nearest older frame fills in), as if it had never arrived: the
        same clip an eager decode on arrival would give.
        """
        eng = self.engine
        if not self._evaluates(sim_time_s):
            return
        while True:
            clip = eng.clips.clip(k, sim_time_s)
            if clip is None:
                return
            for f in clip.frames:
                try:
                    f.rgb  # noqa: B018 (decodes and caches)
                except FrameError as exc:
                    eng.clips.drop_frame(f.tick)
                    self._bad_frame(exc)
                    break
            else:
                return

    def _move_into_engine(self, k: int) -> None:
        for buf, add in (
            (self._frames, self.engine.add_frame),
            (self._objects, self.engine.add_objects),
            (self._egos, self.engine.add_ego),
        ):
            for t in sorted(t for t in buf if t <= k):
                add(buf.pop(t))

    def _new_episode(self, tick: WorldTick) -> bool:
        if self._episode is None:
            return True
        if tick.episode_id != self._episode:
            return True
        return self._last_tick is not None and tick.tick <= self._last_tick

    def _start_episode(self, tick: WorldTick) -> None:
        self.engine.reset(tick.episode_id)
        self._policy_errors_logged = False
        for buf in (self._frames, self._objects, self._egos):
            for t in [t for t in buf if t > tick.tick]:  # leftovers of the last episode
                del buf[t]
        self._episode = tick.episode_id
        log_event(log, "episode", episode_id=tick.episode_id, tick=tick.tick)

    def _missing(self, k: int, camera: str = "stream") -> list[str]:
        """Which of tick k's inputs have not arrived (empty: ready to evaluate)."""
        clips = self.engine.clips
        got_frame = (
            not self.engine.policy.needs_frames
            or camera != "stream"  # query: asked for when needed (_fetch_frames); off: none
            or k in self._frames
            or clips.has(k, "frame")
        )
        got_objs = k in self._objects or clips.has(k, "objects")
        # the ego state too: the gate sees the objects in the ego frame, and the world's
        # topics arrive on separate threads, so tick k's ego may trail its WorldTick
        got_ego = k in self._egos or clips.has(k, "ego")
        return [
            n
            for n, got in (("frame", got_frame), ("objects", got_objs), ("ego", got_ego))
            if not got and n not in self._lost
        ]

    def _lost_gaps(self, k: int, camera: str) -> list[str]:
        """Tick k's inputs that were lost (not decodable) and did not come after all; the
        record of what was lost is then cleared, since tick k+1's come after this ack."""
        kept, self._lost = self._lost, set()
        absent = self._missing(k, camera)
        return [f"{n}:lost" for n in ("frame", "objects", "ego") if n in kept and n in absent]

    async def _wait_inputs(self, k: int, camera: str = "stream") -> list[str]:
        """Wait for tick k's inputs; what is still missing when the wait runs out."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.settings.lockstep_wait_s
        while missing := self._missing(k, camera):
            remaining = deadline - loop.time()
            if remaining <= 0:
                return missing
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), remaining)
        return []

    def _evaluates(self, sim_time_s: float) -> bool:
        """Whether the engine's step at ``sim_time_s`` evaluates a gate that reads pixels."""
        eng = self.engine
        return eng.policy.needs_frames and copy.copy(eng.schedule).due(sim_time_s)

    async def _fetch_frames(self, tick: WorldTick) -> bool:
        """Camera mode query: ask the world for the frames of this evaluation's clip that
        are not here yet (3 of every 7 ticks at 3 Hz, stride 3, instead of all of them).

        The world still holds them (it waits for this tick's command), so the clip is the
        one a streamed camera gives. If the query fails the clip is built from the frames
        that are here, as with dropped frames."""
        if tick.camera == "off" and self.engine.policy.needs_frames:
            if not self.stats["camera_off_ticks"]:
                log.warning("the world has no camera (camera=off): the gate sees no frames")
            self.stats["camera_off_ticks"] += 1
        if tick.camera != "query" or not self._evaluates(tick.sim_time_s):
            return True
        clips = self.engine.clips
        want = [
            t
            for t in clips.targets(tick.tick)
            if t >= 0 and t not in self._frames and not clips.has(t, "frame")
        ]
        if not want:
            return True
        req = CameraRequest(sim_time_s=tick.sim_time_s, ticks=want, episode_id=tick.episode_id)
        try:
            got = await self.bus.query(
                self.bus.keys.camera_query, req, CameraFrames, self.settings.lockstep_wait_s
            )
        except QueryError as exc:
            self.stats["camera_query_errors"] += 1
            log.warning("tick %d: camera frames %s not had: %s", tick.tick, want, exc)
            return False
        missing = set(want) - {f.tick for f in got.frames}
        if got.episode_id != tick.episode_id or missing:
            self.stats["camera_query_errors"] += 1
            log.warning(
                "tick %d: the camera reply (episode %r) lacks ticks %s",
                tick.tick,
                got.episode_id,
                sorted(missing) if missing else want,
            )
            if got.episode_id != tick.episode_id:
                return False
        self.stats["frames_queried"] += len(got.frames)
        for frame in got.frames:
            self._put_frame(frame)
        return not missing

    def _policy_error(self, k: int, exc: Exception) -> None:
        """Count and log what the policy raised: its traceback once per episode, then one
        line (a broken policy raises at every evaluation, 3 times a second)."""
        self.stats["tick_errors"] += 1
        self.stats["policy_errors"] += 1
        first = not self._policy_errors_logged
        self._policy_errors_logged = True
        log.error(
            "tick %d: policy %r raised %s: %s; published 'off' for it%s",
            k,
            self.engine.policy.name,
            type(exc).__name__,
            exc,
            "" if first else " (traceback as before)",
            exc_info=(type(exc), exc, exc.__traceback__) if first else None,
        )

    # --- ticks --------------------------------------------------------------------------
    async def handle_tick(self, tick: WorldTick) -> None:
        if self._new_episode(tick):
            self._start_episode(tick)
        self._last_tick = tick.tick
        self.stats["ticks"] += 1
        k = tick.tick
        lockstep = tick.mode == "lockstep"
        gaps = await self._wait_inputs(k, tick.camera) if lockstep else []
        if gaps:
            self.stats["missing_inputs"] += 1
            log.warning(
                "tick %d: %s not received within %.1f s; evaluating on what arrived (%d so far)",
                k,
                "/".join(gaps),
                self.settings.lockstep_wait_s,
                self.stats["missing_inputs"],
            )
        lost = self._lost_gaps(k, tick.camera)  # (cleared in realtime too)
        if lockstep and lost:
            self.stats["lost_inputs"] += 1
            gaps += lost
        try:
            if not await self._fetch_frames(tick):
                gaps.append("camera")
            self._move_into_engine(k)
            self._decode_clip(k, tick.sim_time_s)
            events = await self.engine.step(k, tick.sim_time_s)
            if (exc := self.engine.last_error) is not None:
                self._policy_error(k, exc)
                gaps.append(GAP_POLICY_ERROR)
        except Exception:  # ack anyway: the chain must not wait out a failed evaluation
            self.stats["tick_errors"] += 1
            log_tick_failure(
                log, "tick %d: evaluation failed; acking it with what was published", k
            )
            events = []
            gaps.append("error")
        for ev in events:
            self.bus.publish(self.bus.keys.trigger, ev)
            self.stats["evaluations"] += 1
            if reports_gate_failure(ev):  # logged by the gate (why, how many so far)
                self.stats["gate_failures"] += 1
                gaps.append(GAP_GATE_ERROR)
        if lockstep:
            ack = LockstepAck(
                sim_time_s=tick.sim_time_s,
                service="trigger",
                tick=k,
                published=self.engine.published,
                episode_id=tick.episode_id,
                gaps=gaps,
            )
            self.bus.publish(self.bus.keys.lockstep("trigger"), ack)

    async def _tick_loop(self, ticks: Subscription[WorldTick]) -> None:
        async for tick in ticks:
            if tick.mode == "realtime":
                while ticks.pending():  # only the newest tick matters in realtime
                    self.stats["skipped_ticks"] += 1
                    tick = await ticks.get()
            try:
                await self.handle_tick(tick)
            except Exception:
                self.stats["tick_errors"] += 1
                log_tick_failure(log, "tick %d failed; going on", tick.tick)

    async def run(self, stop: asyncio.Event) -> None:
        b, keys = self.bus, self.bus.keys
        inputs: list[tuple[str, type, Callable[[Any], None]]] = [
            (keys.objects, ObjectList, lambda o: self._objects.__setitem__(o.tick, o)),
            (keys.ego, EgoState, lambda e: self._egos.__setitem__(e.tick, e)),
        ]
        if self.engine.policy.needs_frames:  # none/periodic/confidence never look at pixels
            inputs.insert(0, (keys.camera, CameraFrame, self._put_frame))
        for key, model, put in inputs:  # stored straight from the bus callback (no task)
            b.subscribe(
                key, model, "queue", 512, callback=self._input(key, put), on_drop=self._drop(key)
            )
        ticks = b.subscribe(keys.tick, WorldTick, "queue", 4096)
        self.ready.set()
        loop_task = asyncio.create_task(self._tick_loop(ticks))
        stopper = asyncio.create_task(stop.wait())
        try:
            await asyncio.wait({loop_task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (stopper, loop_task):
                t.cancel()
            await asyncio.gather(stopper, loop_task, return_exceptions=True)
            await self.engine.policy.aclose()
            gate = getattr(self.engine.policy, "gate", None)
            log_event(
                log,
                "trigger stats",
                **dict(self.stats),
                gate=dict(getattr(gate, "stats", {})),
            )  # bus drops: the runtime's "stopped" line, by topic


async def run_trigger(
    bus: Bus, stop: asyncio.Event, settings: TriggerSettings, policy: Policy | None = None
) -> TriggerNode:
    """Serve the trigger on ``bus`` until ``stop``; the policy is built (models loaded)
    off the event loop unless one is passed in."""
    if policy is None:
        policy = await asyncio.to_thread(build_policy, settings)
    node = TriggerNode(bus, settings, policy)
    log_event(
        log,
        "trigger ready",
        policy=settings.policy,
        backend=policy.backend_name,
        rate_hz=settings.rate_hz,
        k=settings.k,
        m=settings.m,
        latency=settings.latency,
    )
    await node.run(stop)
    return node
