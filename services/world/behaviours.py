"""Agent behaviour policies, registered by name, plus CARLA-style scenario triggers.

An agent holds one behaviour object (composition, not inheritance from physics). Each tick the
world hands the behaviour a :class:`StepContext` and the agent index; the behaviour returns a
longitudinal acceleration along its travel direction and a lateral velocity in the road frame.
Anomalous behaviours fill in an :class:`AnomalyRecord` with the ground-truth onset.

Adding a behaviour is a new class decorated with :func:`register`; nothing else changes.
"""

from __future__ import annotations

import copy
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from shared.messages import EventKind

Range = float | tuple[float, float]
"""A number, or ``[lo, hi]`` sampled uniformly per seed."""


def sample(rng: np.random.Generator, r: Range) -> float:
    if isinstance(r, tuple | list):
        lo, hi = float(r[0]), float(r[1])
        return lo if lo == hi else float(rng.uniform(lo, hi))
    return float(r)


def check_range(v: Any) -> Any:
    if isinstance(v, tuple | list):
        if len(v) != 2:
            raise ValueError("expected a number or a [lo, hi] pair")
        try:
            lo, hi = float(v[0]), float(v[1])
        except (TypeError, ValueError):
            raise ValueError("expected a number or a [lo, hi] pair of numbers") from None
        if lo > hi:
            raise ValueError(f"range [lo, hi] needs lo <= hi, got {list(v)}")
    return v


def _lowest(v: Any) -> float | None:
    """The lower end of a number or range, or None when it is not numeric (pydantic's type
    check then reports it)."""
    lo = v[0] if isinstance(v, tuple | list) else v
    return float(lo) if isinstance(lo, int | float) and not isinstance(lo, bool) else None


def check_nonneg_range(v: Any) -> Any:
    """A magnitude (a speed, distance, time or deceleration): a negative one is a typo, and
    the simulator would otherwise run it with a meaning nobody wrote down."""
    check_range(v)
    lo = _lowest(v)
    if lo is not None and lo < 0:
        raise ValueError("must be >= 0")
    return v


def check_positive_range(v: Any) -> Any:
    """A size (a length or width): it must be > 0."""
    check_range(v)
    lo = _lowest(v)
    if lo is not None and lo <= 0:
        raise ValueError("must be > 0")
    return v


def range_low(r: Range) -> float:
    return float(r[0]) if isinstance(r, tuple | list) else float(r)


def range_high(r: Range) -> float:
    return float(r[1]) if isinstance(r, tuple | list) else float(r)


class Strict(BaseModel):
    """Scenario records: no unknown keys, and no NaN or infinity (``nan`` and ``inf`` are
    valid TOML floats, and would reach the road builder as numbers)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# --- triggers (CARLA scenario-runner conditions) --------------------------------------------
class TriggerSpec(Strict):
    """When an anomaly starts.

    - ``distance``: ego centre within ``distance_m`` of the agent (InTriggerDistanceToVehicle).
    - ``time_to_arrival``: the ego, at its current speed, reaches the agent's s position (or
      ``at_s_m``) within ``tta_s`` seconds (InTimeToArrivalToLocation).
    - ``time``: sim time reaches ``time_s``.

    ``latest_s`` (optional, any kind): fire at this sim time at the latest, so a scripted event
    still happens when the ego never meets the condition (e.g. it hangs back).
    """

    kind: Literal["distance", "time_to_arrival", "time"]
    distance_m: Range = 15.0
    tta_s: Range = 3.0
    time_s: Range = 10.0
    at_s_m: float | None = None
    latest_s: Range | None = None

    _v = field_validator("distance_m", "tta_s", "time_s", "latest_s", mode="after")(
        check_nonneg_range
    )


@dataclass
class Trigger:
    kind: str
    value: float
    at_s_m: float | None = None
    latest_s: float | None = None

    @classmethod
    def build(cls, spec: TriggerSpec, rng: np.random.Generator) -> Trigger:
        value = {
            "distance": spec.distance_m,
            "time_to_arrival": spec.tta_s,
            "time": spec.time_s,
        }[spec.kind]
        latest = sample(rng, spec.latest_s) if spec.latest_s is not None else None
        return cls(spec.kind, sample(rng, value), spec.at_s_m, latest)

    def fired(self, ctx: StepContext, i: int) -> bool:
        if self.latest_s is not None and ctx.time_s >= self.latest_s:
            return True
        if self.kind == "time":
            return ctx.time_s >= self.value
        if self.kind == "distance":
            return math.hypot(ctx.x[i] - ctx.ego_x, ctx.y[i] - ctx.ego_y) <= self.value
        target = self.at_s_m if self.at_s_m is not None else float(ctx.s[i])
        gap = target - ctx.ego_s
        if gap <= 0.0:
            return False
        return gap / max(ctx.ego_speed, 0.1) <= self.value


@dataclass
class AnomalyRecord:
    """Ground truth of one scripted anomaly; ``onset_s`` stays None until it happens."""

    kind: EventKind
    agent_id: int
    agent_name: str
    onset_s: float | None = None
    end_s: float | None = None

    @property
    def key(self) -> str:
        return f"{self.kind.value}:{self.agent_name}"


@dataclass
class StepContext:
    """Everything a behaviour may read this tick (arrays are indexed by agent)."""

    time_s: float
    dt_s: float
    ego_x: float
    ego_y: float
    ego_s: float
    ego_d: float
    ego_speed: float
    ego_length: float
    s: np.ndarray
    d: np.ndarray
    speed: np.ndarray
    vd: np.ndarray
    direction: np.ndarray
    length: np.ndarray
    width: np.ndarray
    x: np.ndarray
    y: np.ndarray
    gap: np.ndarray
    lead_speed: np.ndarray
    road: Any  # RoadMap (kept untyped to avoid an import cycle)


# --- IDM ---------------------------------------------------------------------------------------
class IdmParams(Strict):
    desired_speed_mps: Range = 4.0
    time_headway_s: Range = 1.5
    min_gap_m: Range = 2.0
    max_accel_mps2: float = Field(1.5, gt=0.0)
    comfort_decel_mps2: float = Field(2.0, gt=0.0)
    delta: float = Field(4.0, gt=0.0)

    _v = field_validator("desired_speed_mps", "time_headway_s", "min_gap_m", mode="after")(
        check_nonneg_range
    )


def idm_accel(
    v: float,
    v0: float,
    gap: float,
    v_lead: float,
    T: float = 1.5,
    s0: float = 2.0,
    a: float = 1.5,
    b: float = 2.0,
    delta: float = 4.0,
) -> float:
    """Intelligent Driver Model acceleration (Treiber et al. 2000); gap=inf means free road."""
    # conditional expressions are max() value for value (max keeps the first on ties and
    # NaN), without the builtin call: this runs for every car every tick
    free = 1.0 - (v / v0) ** delta if v0 > 0 else -1.0
    if math.isinf(gap):
        return a * free
    dyn = v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b))
    s_star = s0 + (dyn if dyn > 0.0 else 0.0)
    g = 0.01 if gap < 0.01 else gap
    acc = a * (free - (s_star / g) ** 2)
    return -9.0 if acc < -9.0 else acc


class Idm:
    def __init__(self, p: IdmParams, rng: np.random.Generator) -> None:
        self.v0 = sample(rng, p.desired_speed_mps)
        self.T = sample(rng, p.time_headway_s)
        self.s0 = sample(rng, p.min_gap_m)
        self.a = p.max_accel_mps2
        self.b = p.comfort_decel_mps2
        self.delta = p.delta

    def accel(self, ctx: StepContext, i: int, v0: float | None = None) -> float:
        return self.accel_of(float(ctx.speed[i]), float(ctx.gap[i]), float(ctx.lead_speed[i]), v0)

    def accel_of(self, v: float, gap: float, v_lead: float, v0: float | None = None) -> float:
        """:meth:`accel` from plain floats (the world's fast path for plain lane followers)."""
        return idm_accel(
            v,
            self.v0 if v0 is None else v0,
            gap,
            v_lead,
            self.T,
            self.s0,
            self.a,
            self.b,
            self.delta,
        )


# --- registry ---------------------------------------------------------------------------------
class BehaviourConfig(Strict):
    kind: str
    event: EventKind | Literal["none"] | None = Field(
        default=None, description="override the recorded anomaly kind; none: record nothing"
    )


class Behaviour(ABC):
    """A policy driving one agent. ``phase`` is a short human-readable state name."""

    kind: ClassVar[str]
    Config: ClassVar[type[BehaviourConfig]]
    default_event: ClassVar[EventKind | None] = None

    def __init__(self, cfg: BehaviourConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.phase = "idle"
        self.anomaly: AnomalyRecord | None = None

    def bind(self, agent_id: int, agent_name: str) -> None:
        ev = self.cfg.event
        kind = self.default_event if ev is None else (None if ev == "none" else EventKind(ev))
        if kind is not None:
            self.anomaly = AnomalyRecord(kind, agent_id, agent_name)

    def _start(self, ctx: StepContext, phase: str, i: int) -> None:
        """Enter ``phase``; the anomaly's onset is now, unless agent ``i`` is off the map
        (a time trigger can fire for an agent drawn beyond its end, or one that drove off
        it): no camera sees it, so no trigger can be owed to it."""
        self.phase = phase
        a = self.anomaly
        if a is not None and a.onset_s is None and 0.0 <= float(ctx.s[i]) <= ctx.road.length_m:
            a.onset_s = ctx.time_s

    def _end(self, ctx: StepContext) -> None:
        a = self.anomaly
        if a is not None and a.onset_s is not None and a.end_s is None:
            a.end_s = ctx.time_s

    def clone(self) -> Behaviour:
        """Deep copy of the mutable state; the (never mutated) config is shared."""
        return copy.deepcopy(self, memo={id(self.cfg): self.cfg})

    @abstractmethod
    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        """Return (acceleration along travel direction m/s^2, lateral velocity m/s)."""


BEHAVIOURS: dict[str, type[Behaviour]] = {}


def register(cls: type[Behaviour]) -> type[Behaviour]:
    BEHAVIOURS[cls.kind] = cls
    return cls


class UnknownBehaviourError(ValueError):
    pass


def behaviour_config(data: dict[str, Any]) -> BehaviourConfig:
    """Validate a behaviour table against its registered config (raises ValueError)."""
    if not isinstance(data, dict) or "kind" not in data:
        raise ValueError(f"a behaviour needs a 'kind', one of {sorted(BEHAVIOURS)}")
    kind = data["kind"]
    if kind not in BEHAVIOURS:
        raise UnknownBehaviourError(f"unknown behaviour kind {kind!r}; known: {sorted(BEHAVIOURS)}")
    return BEHAVIOURS[kind].Config.model_validate(data)


def build_behaviour(cfg: BehaviourConfig, rng: np.random.Generator) -> Behaviour:
    return BEHAVIOURS[cfg.kind](cfg, rng)


# --- behaviours -------------------------------------------------------------------------------
class IdmConfig(BehaviourConfig):
    kind: Literal["idm"] = "idm"
    idm: IdmParams = Field(default_factory=IdmParams)


@register
class LaneFollow(Behaviour):
    """Regular traffic: follow the lane with IDM."""

    kind = "idm"
    Config = IdmConfig

    def __init__(self, cfg: IdmConfig, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        self.idm = Idm(cfg.idm, rng)
        self.phase = "follow"

    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        return self.idm.accel(ctx, i), 0.0


class HardBrakeConfig(BehaviourConfig):
    kind: Literal["hard_brake"] = "hard_brake"
    idm: IdmParams = Field(default_factory=IdmParams)
    trigger: TriggerSpec = Field(default_factory=lambda: TriggerSpec(kind="distance"))
    decel_mps2: Range = (5.0, 7.0)
    resume_after_s: Range | None = None

    _v = field_validator("decel_mps2", "resume_after_s", mode="after")(check_nonneg_range)


@register
class HardBrake(Behaviour):
    """A recognised lead vehicle that drives normally, then brakes abruptly to a full stop."""

    kind = "hard_brake"
    Config = HardBrakeConfig
    default_event = EventKind.HARD_BRAKE

    def __init__(self, cfg: HardBrakeConfig, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        self.idm = Idm(cfg.idm, rng)
        self.trigger = Trigger.build(cfg.trigger, rng)
        self.decel = sample(rng, cfg.decel_mps2)
        self.resume_after_s = (
            sample(rng, cfg.resume_after_s) if cfg.resume_after_s is not None else None
        )
        self.phase = "cruise"
        self.stopped_at: float | None = None

    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        if self.phase == "cruise":
            if self.trigger.fired(ctx, i):
                self._start(ctx, "braking", i)
            else:
                return self.idm.accel(ctx, i), 0.0
        if self.phase == "braking":
            if ctx.speed[i] <= 1e-6:
                self.phase = "stopped"
                self.stopped_at = ctx.time_s
                self._end(ctx)
            else:
                return -self.decel, 0.0
        if self.phase == "stopped":
            if (
                self.resume_after_s is not None
                and self.stopped_at is not None
                and ctx.time_s - self.stopped_at >= self.resume_after_s
            ):
                self.phase = "resumed"
            else:
                return -self.decel, 0.0
        return self.idm.accel(ctx, i), 0.0


class CutInConfig(BehaviourConfig):
    kind: Literal["cut_in"] = "cut_in"
    idm: IdmParams = Field(default_factory=lambda: IdmParams(desired_speed_mps=(5.0, 6.0)))
    trigger: TriggerSpec = Field(default_factory=lambda: TriggerSpec(kind="distance"))
    duration_s: Range = (1.0, 1.8)
    min_lead_m: Range = (0.5, 2.0)
    brake_after_mps2: Range = 0.0
    brake_after_s: Range = 1.5

    _v = field_validator("min_lead_m", mode="before")(check_range)  # < 0: cut in alongside
    _nonneg = field_validator("brake_after_mps2", "brake_after_s", mode="after")(check_nonneg_range)
    _pos = field_validator("duration_s", mode="after")(check_positive_range)  # divides


@register
class CutIn(Behaviour):
    """A two-wheeler (or car) in a neighbouring lane that overtakes and cuts into the ego lane."""

    kind = "cut_in"
    Config = CutInConfig
    default_event = EventKind.CUT_IN

    def __init__(self, cfg: CutInConfig, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        self.idm = Idm(cfg.idm, rng)
        self.trigger = Trigger.build(cfg.trigger, rng)
        self.duration = sample(rng, cfg.duration_s)
        self.min_lead = sample(rng, cfg.min_lead_m)
        self.brake_after = sample(rng, cfg.brake_after_mps2)
        self.brake_after_s = sample(rng, cfg.brake_after_s)
        self.phase = "approach"
        self.target_d: float | None = None
        self.vd = 0.0
        self.t_done: float | None = None

    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        if self.phase == "approach":
            ahead = (ctx.s[i] - ctx.ego_s) * ctx.direction[i] - (
                ctx.length[i] + ctx.ego_length
            ) / 2.0
            if ahead >= self.min_lead and self.trigger.fired(ctx, i):
                lane = ctx.road.lane_at(ctx.ego_d)
                if lane is not None and abs(lane.d_m - ctx.d[i]) > 0.3:
                    self.target_d = lane.d_m
                    self.vd = (self.target_d - float(ctx.d[i])) / self.duration
                    self._start(ctx, "cutting", i)
            if self.phase == "approach":
                return self.idm.accel(ctx, i), 0.0
        if self.phase == "cutting":
            assert self.target_d is not None
            rest = self.target_d - float(ctx.d[i])
            if abs(rest) <= abs(self.vd) * ctx.dt_s:
                self.phase = "cut"
                self.t_done = ctx.time_s
                self._end(ctx)
                return self.idm.accel(ctx, i), rest / ctx.dt_s
            return self.idm.accel(ctx, i), self.vd
        if (
            self.brake_after > 0
            and self.t_done is not None
            and ctx.time_s - self.t_done < self.brake_after_s
        ):
            return -self.brake_after, 0.0
        return self.idm.accel(ctx, i), 0.0


class WalkConfig(BehaviourConfig):
    kind: Literal["walk"] = "walk"
    walk_speed_mps: Range = (1.0, 1.5)
    direction: Literal[1, -1] = 1

    _v = field_validator("walk_speed_mps", mode="after")(check_nonneg_range)


@register
class Walk(Behaviour):
    """A pedestrian walking along the sidewalk."""

    kind = "walk"
    Config = WalkConfig

    def __init__(self, cfg: WalkConfig, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        self.v = sample(rng, cfg.walk_speed_mps)
        self.phase = "walk"

    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        return self.accel_of(float(ctx.speed[i]), ctx.dt_s), 0.0

    def accel_of(self, v: float, dt_s: float) -> float:
        """:meth:`act`'s acceleration from plain floats (the world's fast path)."""
        return (self.v - v) / dt_s


class CrossConfig(BehaviourConfig):
    kind: Literal["jaywalk", "crosswalk_cross"] = "jaywalk"
    trigger: TriggerSpec = Field(
        default_factory=lambda: TriggerSpec(kind="time_to_arrival", tta_s=(2.5, 4.0))
    )
    walk_speed_mps: Range = 0.0
    cross_speed_mps: Range = (1.4, 2.2)
    pause_s: Range = 0.0
    pause_at_d_m: float | None = None

    _v = field_validator("walk_speed_mps", "cross_speed_mps", "pause_s", mode="after")(
        check_nonneg_range
    )


class _Cross(Behaviour):
    """A pedestrian that waits (or strolls) on the sidewalk, then suddenly crosses the road."""

    Config = CrossConfig
    default_event = EventKind.JAYWALK

    def __init__(self, cfg: CrossConfig, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        self.trigger = Trigger.build(cfg.trigger, rng)
        self.walk = sample(rng, cfg.walk_speed_mps)
        self.cross = sample(rng, cfg.cross_speed_mps)
        self.pause = sample(rng, cfg.pause_s)
        self.pause_at = cfg.pause_at_d_m
        self.phase = "wait" if self.walk == 0 else "stroll"
        self.sign = 0.0
        self.target_d = 0.0
        self.paused_at: float | None = None

    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        road = ctx.road
        if self.phase in ("wait", "stroll"):
            if self.trigger.fired(ctx, i):
                d = float(ctx.d[i])
                self.sign = -1.0 if d > 0 else 1.0
                other = [w for w in road.sidewalks if (w.centre_d_m > 0) != (d > 0)]
                self.target_d = (
                    other[0].centre_d_m
                    if other
                    else (road.road_right_m - 1.0 if d > 0 else road.road_left_m + 1.0)
                )
                self._start(ctx, "crossing", i)
            else:
                return (self.walk - float(ctx.speed[i])) / ctx.dt_s, 0.0
        if self.phase == "crossing":
            d = float(ctx.d[i])
            if (
                self.pause > 0
                and self.pause_at is not None
                and self.paused_at is None
                and (d - self.pause_at) * self.sign >= 0
            ):
                self.paused_at = ctx.time_s
                self.phase = "paused"
                return -float(ctx.speed[i]) / ctx.dt_s, 0.0
            on_road = road.road_right_m - 0.3 < d < road.road_left_m + 0.3
            if not on_road and (d - self.target_d) * self.sign > -2.0 and d * self.sign > 0:
                self._end(ctx)
            if (self.target_d - d) * self.sign <= 0:
                self.phase = "crossed"
                self._end(ctx)
                return -float(ctx.speed[i]) / ctx.dt_s, 0.0
            return -float(ctx.speed[i]) / ctx.dt_s, self.sign * self.cross
        if self.phase == "paused":
            assert self.paused_at is not None
            if ctx.time_s - self.paused_at >= self.pause:
                self.phase = "crossing"
                return 0.0, self.sign * self.cross
            return 0.0, 0.0
        return -float(ctx.speed[i]) / ctx.dt_s, 0.0


@register
class Jaywalk(_Cross):
    """Crossing mid-block, away from any crosswalk."""

    kind = "jaywalk"


@register
class CrosswalkCross(_Cross):
    """Crossing at an unsignalised crosswalk: as ``jaywalk``; the scenario places the agent
    (its position range must meet a crosswalk's, docs/scenarios.md)."""

    kind = "crosswalk_cross"


class StaticConfig(BehaviourConfig):
    kind: Literal["static"] = "static"
    trigger: TriggerSpec = Field(
        default_factory=lambda: TriggerSpec(kind="distance", distance_m=25.0)
    )


@register
class Static(Behaviour):
    """Never moves. For ``unknown`` objects (dropped cargo) the onset is when the trigger fires
    (by default: the ego comes within 25 m, i.e. the obstacle becomes relevant)."""

    kind = "static"
    Config = StaticConfig
    default_event = EventKind.STATIC_OBSTACLE

    def __init__(self, cfg: StaticConfig, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        self.trigger = Trigger.build(cfg.trigger, rng)
        self.phase = "static"

    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        if self.anomaly is not None:
            if self.anomaly.onset_s is None and self.trigger.fired(ctx, i):
                self._start(ctx, "static", i)
            elif ctx.ego_s - ctx.ego_length / 2 > ctx.s[i] + ctx.length[i] / 2:
                self._end(ctx)  # the ego has passed it
        return -float(ctx.speed[i]) / ctx.dt_s, 0.0


class SlowTrafficConfig(BehaviourConfig):
    kind: Literal["slow_traffic"] = "slow_traffic"
    idm: IdmParams = Field(
        default_factory=lambda: IdmParams(
            desired_speed_mps=(0.8, 1.5), time_headway_s=1.0, min_gap_m=1.5
        )
    )
    trigger: TriggerSpec = Field(
        default_factory=lambda: TriggerSpec(kind="distance", distance_m=(15.0, 20.0))
    )
    stop_go_amplitude: Range = (0.3, 0.7)
    stop_go_period_s: Range = (6.0, 10.0)

    _v = field_validator("stop_go_amplitude", mode="after")(check_nonneg_range)
    _pos = field_validator("stop_go_period_s", mode="after")(check_positive_range)  # divides


@register
class SlowTraffic(Behaviour):
    """Dense slow stop-and-go traffic: IDM with a low, oscillating desired speed."""

    kind = "slow_traffic"
    Config = SlowTrafficConfig
    default_event = EventKind.SLOW_TRAFFIC

    def __init__(self, cfg: SlowTrafficConfig, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        self.idm = Idm(cfg.idm, rng)
        self.trigger = Trigger.build(cfg.trigger, rng)
        self.amp = sample(rng, cfg.stop_go_amplitude)
        self.period = sample(rng, cfg.stop_go_period_s)
        self.phase0 = float(rng.uniform(0, 2 * math.pi))
        self.phase = "slow"

    def act(self, ctx: StepContext, i: int) -> tuple[float, float]:
        if self.anomaly is not None:
            if self.anomaly.onset_s is None and self.trigger.fired(ctx, i):
                self._start(ctx, "slow", i)
            elif ctx.ego_s - ctx.ego_length / 2 > ctx.s[i] + ctx.length[i] / 2:
                self._end(ctx)  # the ego has passed it
        v0 = self.idm.v0 * (
            1.0 + self.amp * math.sin(2 * math.pi * ctx.time_s / self.period + self.phase0)
        )
        return self.idm.accel(ctx, i, max(v0, 0.05)), 0.0
