"""Wire messages of the EAMP bus: one versioned pydantic model per topic.

Every message carries ``sim_time_s``: the simulation time of the data it was computed from,
so a consumer can gate its effect on (input time + latency) and lockstep runs stay
deterministic. Units are in the field names. docs/protocol.md documents the same fields.
"""

from __future__ import annotations

import math
import operator
from enum import StrEnum
from itertools import pairwise
from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, Strict, field_validator


class Strategy(StrEnum):
    """The discrete strategy set S of the paper (eq. 9)."""

    CRUISE = "cruise"
    FOLLOW = "follow"
    YIELD = "yield"
    NUDGE = "nudge"
    OVERTAKE = "overtake"
    STOP = "stop"


STRATEGIES: tuple[Strategy, ...] = tuple(Strategy)


class ObjectClass(StrEnum):
    CAR = "car"
    TWO_WHEELER = "two_wheeler"
    PEDESTRIAN = "pedestrian"
    UNKNOWN = "unknown"


class EventKind(StrEnum):
    """Kinds of scripted anomaly with a recorded ground-truth onset."""

    JAYWALK = "jaywalk"
    CUT_IN = "cut_in"
    HARD_BRAKE = "hard_brake"
    STATIC_OBSTACLE = "static_obstacle"
    SLOW_TRAFFIC = "slow_traffic"


def _integer(value: object) -> object:
    """A numpy integer as the int it is (the world builds messages from arrays); anything
    else is left for the strict check, which refuses a bool, a string or a float."""
    if type(value) is int or isinstance(value, bool) or not hasattr(value, "__index__"):
        return value
    return operator.index(value)


def _boolean(value: object) -> object:
    """A numpy bool (a comparison of array values) as the bool it is; anything else is left
    for the strict check, which refuses 1, "true" and the like."""
    kind = type(value)
    if kind.__module__ == "numpy" and kind.__name__ in ("bool", "bool_"):
        return bool(value)
    return value


# Numbers on the wire are numbers, and flags are booleans: pydantic's lax mode would take
# "4.2" or false for a speed, 5.0 or "5" for a tick and 1 or "yes" for a flag, and a
# publisher's bug would pass as data. A float field still takes an int (a hand-written 0).
Bool = Annotated[bool, BeforeValidator(_boolean), Strict()]
Float = Annotated[float, Strict()]
Int = Annotated[int, BeforeValidator(_integer), Strict()]


class Record(BaseModel):
    """Base of nested records: strict, immutable, no unknown keys, and no NaN or infinity
    (msgpack carries them, and one would reach the solver or a model as a number)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Message(Record):
    """Base of every bus payload."""

    SCHEMA: ClassVar[str] = "eamp.Message"
    schema_version: Literal[1] = 1
    sim_time_s: Float = Field(ge=0.0, description="sim time of the input data, seconds")


class CameraFrame(Message):
    """One front-camera image (JPEG bytes, or raw rgb8 with width/height)."""

    SCHEMA: ClassVar[str] = "eamp.CameraFrame"
    tick: Int = Field(ge=0)
    encoding: Literal["jpeg", "rgb8"]
    width: Int = Field(gt=0)
    height: Int = Field(gt=0)
    data: bytes
    fov_deg: Float = Field(default=90.0, gt=0.0, lt=180.0)
    camera_height_m: Float = 1.2


class EgoState(Message):
    """The robot's pose and motion at one tick (world frame)."""

    SCHEMA: ClassVar[str] = "eamp.EgoState"
    tick: Int = Field(ge=0)
    x_m: Float
    y_m: Float
    yaw_rad: Float
    speed_mps: Float
    steer_rad: Float = 0.0
    accel_mps2: Float = 0.0
    wheelbase_m: Float = Field(default=1.0, gt=0.0)
    length_m: Float = Field(default=1.6, gt=0.0)
    width_m: Float = Field(default=0.9, gt=0.0)


class TrackedObject(Record):
    """One perceived road user or obstacle (centre of its box, world frame)."""

    id: Int
    cls: ObjectClass
    x_m: Float
    y_m: Float
    yaw_rad: Float
    vx_mps: Float
    vy_mps: Float
    length_m: Float = Field(gt=0.0)
    width_m: Float = Field(gt=0.0)
    confidence: Float = Field(ge=0.0, le=1.0)


class ObjectList(Message):
    """Everything perception tracks at one tick, within sensor range and not occluded."""

    SCHEMA: ClassVar[str] = "eamp.ObjectList"
    tick: Int = Field(ge=0)
    objects: list[TrackedObject] = Field(default_factory=list)


MIN_SEGMENT_M = 1e-9  # shorter route segments are repeated points (RouteGeometry drops them)


class RoutePoint(Record):
    """A centreline point of the ego lane with the drivable corridor around it.

    ``left_bound_m``/``right_bound_m`` are distances from the point to the drivable road's
    edges, measured perpendicular to the route (left positive): the whole carriageway,
    oncoming lanes and shoulder included (the route says nothing of lane directions). So
    ``left_bound_m`` above one lane width means there is road to the left, not that it is
    a lane in the ego's direction; what is in it is in the object list.
    """

    x_m: Float
    y_m: Float
    left_bound_m: Float = Field(gt=0.0)
    right_bound_m: Float = Field(gt=0.0)
    speed_limit_mps: Float = Field(gt=0.0)


class Route(Message):
    """The global route (shared A* path): the nominal reference path P_nom."""

    SCHEMA: ClassVar[str] = "eamp.Route"
    route_id: str
    lane_width_m: Float = Field(gt=0.0)
    points: list[RoutePoint] = Field(min_length=2)

    @field_validator("points")
    @classmethod
    def _distinct(cls, v: list[RoutePoint]) -> list[RoutePoint]:
        # a path the controller can follow (RouteGeometry drops the shorter segments)
        if not any(
            math.hypot(b.x_m - a.x_m, b.y_m - a.y_m) > MIN_SEGMENT_M for a, b in pairwise(v)
        ):
            raise ValueError("a route needs at least two distinct points")
        return v


class WorldTick(Message):
    """The world has published all sensor data of tick ``tick``."""

    SCHEMA: ClassVar[str] = "eamp.WorldTick"
    tick: Int = Field(ge=0)
    dt_s: Float = Field(gt=0.0)
    mode: Literal["lockstep", "realtime"]
    episode_id: str = ""
    camera: Literal["stream", "query", "off"] = Field(
        default="stream",
        description="how this tick's camera frame is had: published on the camera topic "
        "before this tick (stream), rendered on request by the world's camera queryable "
        "(query), or not at all (off)",
    )


#: a short lowercase name (a trigger policy's, a method's): it travels in every TriggerEvent
NAME_PATTERN = r"^[a-z][a-z0-9_-]{0,31}$"


class TriggerEvent(Message):
    """One gate evaluation (eq. 5-8); takes effect at sim_time_s + latency_ms / 1000."""

    SCHEMA: ClassVar[str] = "eamp.TriggerEvent"
    eval_id: Int = Field(ge=0)
    raw: Bool
    filtered: Bool
    description: str = ""
    gate_error: str = Field(
        default="",
        description="why the gate's answer was unusable, so raw is 0: 'unparseable' (the "
        "model answered, not in the format), or the gate did not answer ('timeout', "
        "'connection_error', 'http_error', 'bad_response', 'error'); '' when it answered",
    )
    policy: str = Field(
        pattern=NAME_PATTERN,
        description="the trigger's policy: none, periodic, confidence, pcset, or a replacement "
        "trigger's own name (informational: no reader acts on it)",
    )
    backend: str = ""
    latency_ms: Float = Field(ge=0.0)


class StrategyDecision(Message):
    """One strategy choice (eq. 9); takes effect at sim_time_s + latency_ms / 1000."""

    SCHEMA: ClassVar[str] = "eamp.StrategyDecision"
    strategy: Strategy
    confidence: Float = Field(ge=0.0, le=1.0)
    rationale: str = ""
    backend: str
    model: str = ""
    latency_ms: Float = Field(ge=0.0)
    trigger_eval_id: Int | None = None
    fallback: str | None = Field(default=None, description="why a fallback answered, if one did")


class ControlCommand(Message):
    """The controller's input for one tick, with how the solve went."""

    SCHEMA: ClassVar[str] = "eamp.ControlCommand"
    tick: Int = Field(ge=0)
    episode_id: str = Field(
        default="",
        description="the WorldTick's episode_id; a world ignores a command of another "
        "episode (a late one of the last), empty: not said",
    )
    speed_mps: Float
    steer_rad: Float
    active_strategy: Strategy | None = None
    solve_ms: Float = Field(ge=0.0, default=0.0)
    solver_status: str = "ok"
    fallback: str | None = Field(
        default=None,
        description="none, rescue_solver (the plan of a second solver after the first "
        "failed), shifted_plan, emergency_stop or back_off (reversing out of a blocked pass; "
        "speed_mps < 0)",
    )
    lockstep_gaps: list[str] = Field(
        default_factory=list,
        description="lockstep: what tick k was solved without (its wait ran out, an upstream "
        "was gone, an input arrived but did not decode as 'what:lost', or an upstream ack's "
        "gaps as 'service:what'); empty: the tick is exact",
    )


class EpisodeMetrics(Record):
    """End-of-episode metrics; see docs/world.md (section Metrics) for the definitions."""

    success: Bool
    collision: Bool
    timeout: Bool
    min_ttc_s: Float | None = Field(description="worst-case constant-velocity TTC; None: never")
    ftime_s: Float
    tlen_m: Float
    svar_mps: Float = Field(description="standard deviation of the ego speed over the episode")
    min_distance_m: Float | None = None
    triggers: Int = 0
    false_triggers_per_min: Float = 0.0
    trigger_delays_s: dict[str, Float | None] = Field(default_factory=dict)
    strategies: dict[str, Int] = Field(default_factory=dict)
    watchdog_stops: Int = 0
    road_departures: Int = Field(
        default=0, ge=0, description="times the ego's footprint left the drivable road"
    )
    lockstep_gaps: Int = Field(
        default=0,
        ge=0,
        description="lockstep ticks whose command carried gaps: the episode may not repeat exactly",
    )
    lockstep_gap_kinds: dict[str, Int] = Field(
        default_factory=dict,
        description="per kind of gap in the commands (ControlCommand.lockstep_gaps, counts "
        "as '#': 'trigger:#/#'), the ticks that carried it; a kind ending in 'error' means a "
        "service's tick raised there ('trigger:policy-error': the trigger's policy) or its "
        "model gave no answer ('trigger:gate-error'), so the episode is not the method's",
    )
    fallbacks: dict[str, Int] = Field(
        default_factory=dict,
        description="ticks driven by a controller fallback, by its kind (ControlCommand.fallback; "
        "rescue_solver counts plans the primary solver gave up on)",
    )


class EpisodeStatus(Message):
    """Episode life cycle; the final one carries the metrics and the robot's final state."""

    SCHEMA: ClassVar[str] = "eamp.EpisodeStatus"
    episode_id: str
    scenario: str
    seed: Int
    tick: Int = Field(ge=0)
    state: Literal["running", "success", "collision", "timeout", "aborted"]
    reason: str = ""
    metrics: EpisodeMetrics | None = None
    ego: EgoState | None = Field(
        default=None,
        description="in the final status: the robot's state at tick, the one the last command "
        "led to (no EgoState is published for it)",
    )


class LockstepAck(Message):
    """Lockstep barrier: ``service`` has finished tick ``tick``.

    ``published`` counts every message the service has published on its output topic in
    this episode, so a consumer can wait until it has *received* that many before acting
    on the tick (ordering across keys is then irrelevant).
    """

    SCHEMA: ClassVar[str] = "eamp.LockstepAck"
    service: str
    tick: Int = Field(ge=0)
    published: Int = Field(ge=0)
    episode_id: str = ""
    gaps: list[str] = Field(
        default_factory=list,
        description="what the service went on without for this tick (its wait ran out, an "
        "input did not decode as 'what:lost', a query failed, the tick raised, its model gave "
        "no answer as 'gate-error'); empty: the tick is exact",
    )


#: the ack gaps of a tick that did not run as the method is configured: the trigger's policy
#: raised, or its gate gave no answer (a consumer sees them as ``trigger:<gap>``)
GAP_POLICY_ERROR = "policy-error"
GAP_GATE_ERROR = "gate-error"


class StrategyQuery(Message):
    """Request body of the ``strategy/query`` queryable. ``POST /v1/strategy`` takes the same
    fields as JSON, with base64 images (``services.strategy.schemas.StrategyRequest``)."""

    SCHEMA: ClassVar[str] = "eamp.StrategyQuery"
    image: CameraFrame
    clip: list[CameraFrame] = Field(
        default_factory=list,
        max_length=3,
        description="newest first, each the size of image; the teacher sees it instead",
    )
    ego: EgoState
    description: str = ""
    objects: ObjectList | None = None
    backend: str | None = None


class CameraRequest(Message):
    """Request body of the world's ``world/camera`` queryable: the frames of recent ticks."""

    SCHEMA: ClassVar[str] = "eamp.CameraRequest"
    ticks: list[Int] = Field(min_length=1, max_length=8)
    episode_id: str = Field(default="", description="empty: the world's current episode")

    @field_validator("ticks")
    @classmethod
    def _non_negative(cls, v: list[int]) -> list[int]:
        if any(t < 0 for t in v):
            raise ValueError(f"ticks must be >= 0, got {v}")
        return v


class CameraFrames(Message):
    """Reply of the ``world/camera`` queryable: the requested frames the world still holds
    (its recent history), oldest first; a tick it no longer holds or has not reached yet
    is left out."""

    SCHEMA: ClassVar[str] = "eamp.CameraFrames"
    episode_id: str
    frames: list[CameraFrame]


class EpisodeRequest(Message):
    """Request body of the ``world/episode`` queryable of a world that serves episodes
    (``EAMP_WORLD_SERVE``): run this episode next. The reply is the episode's first
    ``EpisodeStatus`` (``state="running"``, ``reason="accepted"``); the rest of the episode
    is on the usual topics."""

    SCHEMA: ClassVar[str] = "eamp.EpisodeRequest"
    scenario: str = Field(min_length=1, description="shipped scenario name or file path")
    seed: Int = Field(ge=0)
    episode_id: str = Field(min_length=1)
    mode: Literal["lockstep", "realtime"] = "lockstep"
    time_limit_s: Float | None = Field(
        default=None, gt=0.0, description="override the scenario's time limit (sim s)"
    )
    camera: Literal["stream", "query", "off"] | None = Field(
        default=None, description="the world's camera mode for this episode; None: its setting"
    )
    wait_for: list[str] | None = Field(
        default=None, description="services whose tokens must be visible first; None: setting"
    )


MESSAGE_TYPES: tuple[type[Message], ...] = (
    CameraFrame,
    EgoState,
    ObjectList,
    Route,
    WorldTick,
    TriggerEvent,
    StrategyDecision,
    ControlCommand,
    EpisodeStatus,
    LockstepAck,
    StrategyQuery,
    CameraRequest,
    CameraFrames,
    EpisodeRequest,
)
