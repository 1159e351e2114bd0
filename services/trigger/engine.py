"""The trigger's per-tick logic, shared by the bus node and the in-process benchmark.

Feed it decoded frames, objects and ego states; call :meth:`TriggerEngine.step` once per
tick. On evaluation ticks it builds the clip, asks the policy and returns the
TriggerEvent to publish (with the latency from the profile). No bus, no sockets: the
wall clock is injected, used only for the ``measured`` latency.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from services.trigger.backends.base import UNPARSEABLE
from services.trigger.clip import Clip, ClipBuilder, Frame
from services.trigger.latency import LatencyProfile
from services.trigger.policies import Decision, Policy
from services.trigger.schedule import EvalSchedule
from shared.messages import EgoState, ObjectList, TriggerEvent

# how an evaluation whose policy raised is described: it is published as "off", and whoever
# reads the events (``eamp run`` in realtime, where no lockstep ack carries the gap) finds it
POLICY_ERROR_PREFIX = "policy error: "


def reports_policy_error(event: TriggerEvent) -> bool:
    """Whether this event stands for an evaluation whose policy raised."""
    return event.description.startswith(POLICY_ERROR_PREFIX)


def is_gate_failure(reason: str) -> bool:
    """Whether a gate error reason means no answer (timeout, connection refused...): the raw
    0 is then the service's, not the model's, so the episode is no result of the method. An
    answer out of format is the model's own."""
    return bool(reason) and reason != UNPARSEABLE


def reports_gate_failure(event: TriggerEvent) -> bool:
    """Whether the gate gave no answer for this evaluation (:func:`is_gate_failure`)."""
    return is_gate_failure(event.gate_error)


class TriggerEngine:
    def __init__(
        self,
        policy: Policy,
        latency: LatencyProfile,
        rate_hz: float = 3.0,
        clip_stride_ticks: int = 3,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.policy = policy
        self.latency = latency
        self.schedule = EvalSchedule(rate_hz)
        self.clips = ClipBuilder(clip_stride_ticks)
        self.clock = clock
        self.published = 0
        self.episode_id: str | None = None
        self.last_event: TriggerEvent | None = None
        # what the policy raised at the last evaluation (its event then says "off")
        self.last_error: Exception | None = None

    def _event(self, d: Decision, sim_time_s: float, measured_ms: float) -> TriggerEvent:
        """The event of decision ``d``; TypeError when ``d`` is no Decision, ValidationError
        when its fields are no bools and string (a policy of one's own may return anything;
        numpy bools pass, as the message converts them)."""
        if not isinstance(d, Decision):
            raise TypeError(f"evaluate returned {type(d).__name__}, not a Decision")
        return TriggerEvent(
            sim_time_s=sim_time_s,
            eval_id=self.published,
            raw=d.raw,
            filtered=d.filtered,
            description=d.description,
            gate_error=d.gate_error,
            policy=self.policy.name,
            backend=self.policy.backend_name,
            latency_ms=round(self.latency.latency_ms(measured_ms), 3),
        )

    def reset(self, episode_id: str = "") -> None:
        """Start a new episode: empty history, filter, schedule and event count."""
        self.episode_id = episode_id
        self.schedule.reset()
        self.clips.reset()
        self.policy.reset()
        self.published = 0
        self.last_event = None

    def add_frame(self, frame: Frame) -> None:
        self.clips.add_frame(frame)

    def add_objects(self, objects: ObjectList) -> None:
        self.clips.add_objects(objects)

    def add_ego(self, ego: EgoState) -> None:
        self.clips.add_ego(ego)

    @property
    def filtered(self) -> bool:
        """The zero-order-held filtered bit."""
        return bool(self.last_event and self.last_event.filtered)

    async def step(self, tick: int, sim_time_s: float) -> list[TriggerEvent]:
        """Evaluate if ``tick`` is an evaluation tick; the events to publish (0 or 1). A
        policy that raises, or returns no proper Decision, gives an "off" event whose
        description says why, and ``last_error`` holds the exception."""
        self.last_error = None
        if self.policy.needs_frames and not self.clips.has_frame():
            return []
        if not self.schedule.due(sim_time_s):
            return []
        clip = self.clips.clip(tick, sim_time_s)
        if clip is None:
            clip = Clip(tick, sim_time_s, ())
        t0 = self.clock()
        try:
            d = await self.policy.evaluate(clip)
            measured_ms = (self.clock() - t0) * 1000.0
            ev = self._event(d, sim_time_s, measured_ms)
        except Exception as exc:  # a policy's bug: said "off", and the node flags the tick
            measured_ms = (self.clock() - t0) * 1000.0
            self.last_error = exc
            off = Decision(False, False, f"{POLICY_ERROR_PREFIX}{type(exc).__name__}: {exc}"[:200])
            ev = self._event(off, sim_time_s, measured_ms)
        self.published += 1
        self.last_event = ev
        return [ev]
