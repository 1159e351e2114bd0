"""Backing off a blocked pass, pure (no I/O).

The SMPC plans forward only (its speed input is >= 0). A robot that has stopped close behind
something it is to pass (``overtake``, ``nudge``) can stay there for good: from that close
no forward path clears the object within the steering limits, and standing still is the
plan's optimum. A driver backs up a little and tries again, and so does :class:`Backoff`:
after ``stuck_s`` of standstill with a passing strategy and an object in the path within
``blocked_gap_m``, it reverses for ``distance_m`` (less if something is behind or the road's
edge is), steering so the robot comes back in line with the road (:func:`backoff_steer`),
then hands back to the SMPC. It never starts while the strategy is another one, so waiting
(yield, stop, follow) stays waiting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.controller.prediction import ellipse_axes
from services.controller.route import RouteGeometry
from shared.messages import ControlCommand, EgoState, ObjectList, Strategy, TrackedObject

PASSING = frozenset({Strategy.OVERTAKE, Strategy.NUDGE})
FALLBACK_BACK_OFF = "back_off"  # ControlCommand.fallback of a back-off's commands


class BackoffSettings(BaseModel):
    """When to back off and how far (``EAMP_CONTROLLER_BACKOFF__*``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    enabled: bool = True
    stuck_s: float = Field(3.0, gt=0.0, description="standstill (sim s) before backing off")
    still_mps: float = Field(0.05, gt=0.0, description="below this speed the robot stands")
    blocked_gap_m: float = Field(
        4.0, gt=0.0, description="an object in the path this close ahead (box to box)"
    )
    distance_m: float = Field(2.5, gt=0.0, description="how far to back up")
    speed_mps: float = Field(0.5, gt=0.0, description="reversing speed")
    clear_behind_m: float = Field(
        1.0,
        ge=0.0,
        description="never closer to anything behind; nor backing this far more would take "
        "a rear corner over the road's edge",
    )
    band_margin_m: float = Field(0.3, ge=0.0, description="lateral margin of 'in the path'")
    ahead: Literal["keep_out", "boxes"] = Field(
        "keep_out",
        description="what blocks the way ahead: an object whose SMPC keep-out ellipse reaches "
        "the robot's path (keep_out), or only one whose box is in its lateral band (boxes)",
    )
    heading_gain_per_s: float = Field(
        0.5,
        ge=0.0,
        description="while reversing, steer so the heading error to the road decays at this "
        "rate (0: reverse straight, the rule before 2026-12-24)",
    )
    cooldown_s: float = Field(5.0, ge=0.0, description="sim s after one before the next")
    max_per_episode: int = Field(3, ge=0, description="so a hopeless pass does not oscillate")


def keep_out_reach(ego: EgoState, o: TrackedObject, d_min_m: float, margin_rad: float) -> float:
    """How far across the ego's heading, from the object's centre, the SMPC keeps the ego's
    centre away: its ellipse (:func:`~services.controller.prediction.predict_obstacles`,
    the same semi-axes) widened by ``d_min_m``, as the constraint widens it unless it pays
    for slack."""
    delta = o.yaw_rad - ego.yaw_rad
    a, b = ellipse_axes(
        o.length_m, o.width_m, 0.5 * ego.length_m, 0.5 * ego.width_m, np.array(-delta), margin_rad
    )
    return math.hypot(
        (float(a) + d_min_m) * math.sin(delta), (float(b) + d_min_m) * math.cos(delta)
    )


def path_gaps(
    ego: EgoState,
    objects: ObjectList,
    margin_m: float,
    keep_out_m: float | None = None,
    heading_margin_rad: float = 0.0,
) -> tuple[float, float]:
    """(gap ahead, gap behind) in metres from the ego's box to the nearest object box that
    blocks its way, both boxes projected on the ego's axes (inf: none).

    An object blocks when its box is in the ego's lateral band (``margin_m`` wider than the
    two boxes). With ``keep_out_m`` (the active template's ``d_min_m``), one centred ahead
    of the ego's front also blocks when its SMPC keep-out (:func:`keep_out_reach`) reaches
    the ego's centre line: two objects whose keep-outs meet close the way between them to
    the planner. Behind, only boxes count (the back-off reverses off the plan, nearly straight)."""
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    ahead = behind = math.inf
    for o in objects.objects:
        dx, dy = o.x_m - ego.x_m, o.y_m - ego.y_m
        along, across = c * dx + s * dy, -s * dx + c * dy
        rc, rs = abs(math.cos(o.yaw_rad - ego.yaw_rad)), abs(math.sin(o.yaw_rad - ego.yaw_rad))
        half_along = 0.5 * (rc * o.length_m + rs * o.width_m)
        half_across = 0.5 * (rs * o.length_m + rc * o.width_m)
        in_band = abs(across) <= 0.5 * ego.width_m + half_across + margin_m
        gap = abs(along) - 0.5 * ego.length_m - half_along
        if along < 0.0:
            if in_band:
                behind = min(behind, gap)
            continue
        kept_out = (
            keep_out_m is not None
            and along > 0.5 * ego.length_m
            and abs(across) <= keep_out_reach(ego, o, keep_out_m, heading_margin_rad)
        )
        if in_band or kept_out:
            ahead = min(ahead, gap)
    return ahead, behind


def rear_edge_margins(ego: EgoState, geom: RouteGeometry, back_m: float) -> np.ndarray:
    """How far inside the road (m) each of the ego's two rear corners is after backing
    ``back_m`` straight (negative: off it), from the route's corridor bounds."""
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    rear = 0.5 * ego.length_m + back_m
    hw = 0.5 * ego.width_m
    corners = [(ego.x_m - c * rear - s * side, ego.y_m - s * rear + c * side) for side in (hw, -hw)]
    arc, lat = geom.project_many(np.array(corners))
    return np.minimum(geom.left_m(arc) - lat, geom.right_m(arc) + lat)


def edge_behind(ego: EgoState, geom: RouteGeometry, back_m: float) -> bool:
    """Whether backing ``back_m`` more would take a rear corner over the road's edge, or
    further over it (a corner already over it while backing parallel does not count)."""
    after = rear_edge_margins(ego, geom, back_m)
    return bool(np.any((after < 0.0) & (after < rear_edge_margins(ego, geom, 0.0))))


@dataclass
class Backoff:
    """The back-off state of one episode; :meth:`update` once per tick."""

    settings: BackoffSettings

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """A new episode."""
        self._still_since: float | None = None
        self._origin: tuple[float, float] | None = None  # where the current back-off began
        self._started_s = 0.0
        self._next_ok_s = -math.inf
        self.count = 0

    @property
    def active(self) -> bool:
        return self._origin is not None

    def update(
        self,
        ego: EgoState,
        objects: ObjectList,
        strategy: Strategy | None,
        geom: RouteGeometry | None = None,
        keep_out_m: float | None = None,
        heading_margin_rad: float = 0.0,
    ) -> float | None:
        """The speed to command while backing off (negative), None to let the SMPC drive.
        With ``geom`` (the route), the road's edge behind counts as something behind. With
        ``keep_out_m`` (the active template's ``d_min_m``) and ``ahead="keep_out"``, so do
        the SMPC's keep-outs ahead (:func:`path_gaps`); without it, boxes only."""
        st, t = self.settings, ego.sim_time_s
        if not st.enabled:
            return None
        stuck = strategy in PASSING and abs(ego.speed_mps) < st.still_mps
        # the gap ahead only decides whether a back-off starts, and the keep-outs are not
        # free (an ellipse per object): only look for them then
        looks = st.ahead == "keep_out" and stuck and self._origin is None
        margin = keep_out_m if looks else None
        ahead, behind = path_gaps(ego, objects, st.band_margin_m, margin, heading_margin_rad)
        could_back = self._origin is not None or stuck  # (the projection is not free either)
        if could_back and geom is not None and edge_behind(ego, geom, st.clear_behind_m):
            behind = 0.0  # the road's edge is within clear_behind_m of the way back
        if self._origin is not None:
            backed = math.hypot(ego.x_m - self._origin[0], ego.y_m - self._origin[1])
            limit_s = 2.0 * st.distance_m / st.speed_mps + 1.0
            if (
                backed >= st.distance_m
                or behind <= st.clear_behind_m
                or strategy not in PASSING
                or t - self._started_s > limit_s
            ):
                self._origin, self._still_since = None, None
                self._next_ok_s = t + st.cooldown_s
                return None
            return -st.speed_mps
        if abs(ego.speed_mps) >= st.still_mps or strategy not in PASSING:
            self._still_since = None
            return None
        if self._still_since is None:
            self._still_since = t
        if (
            t - self._still_since >= st.stuck_s
            and ahead <= st.blocked_gap_m
            and behind > st.clear_behind_m
            and t >= self._next_ok_s
            and self.count < st.max_per_episode
        ):
            self._origin, self._started_s = (ego.x_m, ego.y_m), t
            self.count += 1
            return -st.speed_mps
        return None

    def steer(
        self, ego: EgoState, geom: RouteGeometry, speed_mps: float, steer_max: float
    ) -> float:
        """The steering of a back-off command at ``speed_mps`` (:func:`backoff_steer`)."""
        s_e, _ = geom.project(ego.x_m, ego.y_m)
        heading = geom.heading_rad(s_e)
        return backoff_steer(ego, heading, speed_mps, self.settings.heading_gain_per_s, steer_max)


def backoff_steer(
    ego: EgoState, road_heading_rad: float, speed_mps: float, gain_per_s: float, steer_max: float
) -> float:
    """The steering that, reversing at ``speed_mps`` (< 0), turns the heading error to the road
    down at ``gain_per_s`` (yaw rate = speed tan(steer) / wheelbase, the SMPC's model).

    A robot that stopped turned towards the road's edge (after a nudge, or a pass begun too
    close) stays turned if it reverses straight, and from there no forward plan may clear the
    object either. Backing in line, as a driver does, gives the SMPC a fresh start."""
    if gain_per_s == 0.0 or speed_mps >= 0.0:
        return 0.0
    err = math.remainder(ego.yaw_rad - road_heading_rad, math.tau)
    steer = math.atan(gain_per_s * err * ego.wheelbase_m / -speed_mps)
    return min(max(steer, -steer_max), steer_max)


def backoff_command(
    ego: EgoState, speed_mps: float, strategy: Strategy | None, steer_rad: float
) -> ControlCommand:
    """Reverse at ``speed_mps`` (< 0), steering ``steer_rad``; the SMPC is not asked meanwhile."""
    return ControlCommand(
        sim_time_s=ego.sim_time_s,
        tick=ego.tick,
        speed_mps=speed_mps,
        steer_rad=steer_rad,
        active_strategy=strategy,
        solver_status="not solved: backing off",
        fallback=FALLBACK_BACK_OFF,
    )
