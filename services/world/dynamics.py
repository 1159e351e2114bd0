"""Ego robot: discrete kinematic bicycle (centre-of-gravity form) with actuator limits.

The reference point is the footprint centre; the axles sit wheelbase/2 ahead and behind it.
Per tick (dt = 0.05 s) the commanded speed and steering are rate-limited and clamped, then the
pose is integrated with explicit Euler using the *new* speed and steering:

    v'     = clip(v + clip(v_cmd - v, -brake*dt, accel*dt), -v_rev, v_max)      (v > 0)
    (from standstill both directions are limited by accel; backwards, slowing is braking;
    a change of direction stops for one tick; v_rev = 0: no reverse, as before 2026-12-22)
    delta' = clip(delta + clip(delta_cmd - delta, -rate*dt, rate*dt), -delta_max, delta_max)
    beta   = atan(tan(delta') / 2)
    x'     = x + v' cos(yaw + beta) dt,  y' = y + v' sin(yaw + beta) dt
    yaw'   = yaw + v' sin(beta) / (wheelbase/2) dt
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from services.world.geometry import wrap_angle


class EgoLimits(BaseModel):
    """Physical limits of the delivery robot (documented in docs/world.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    wheelbase_m: float = Field(1.0, gt=0)
    length_m: float = Field(1.6, gt=0)
    width_m: float = Field(0.9, gt=0)
    height_m: float = Field(1.2, gt=0)
    max_speed_mps: float = Field(6.0, gt=0)
    max_steer_rad: float = Field(0.6, gt=0, lt=1.5)
    max_accel_mps2: float = Field(2.0, gt=0)
    max_brake_mps2: float = Field(6.0, gt=0)
    max_reverse_mps: float = Field(1.0, ge=0, description="fastest backwards (0: cannot)")
    max_steer_rate_radps: float = Field(1.5, gt=0)


@dataclass
class EgoDynState:
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float = 0.0
    steer_rad: float = 0.0
    accel_mps2: float = 0.0


def clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def slip_angle(steer_rad: float) -> float:
    """beta: the angle between the heading and the footprint centre's velocity."""
    return math.atan(math.tan(steer_rad) / 2.0)


def bicycle_step(
    st: EgoDynState, speed_cmd_mps: float, steer_cmd_rad: float, dt_s: float, lim: EgoLimits
) -> EgoDynState:
    """One tick of the limited kinematic bicycle; returns a new state (pure)."""
    if not (math.isfinite(speed_cmd_mps) and math.isfinite(steer_cmd_rad)):
        speed_cmd_mps, steer_cmd_rad = 0.0, st.steer_rad
    v0 = st.speed_mps
    brake, accel = lim.max_brake_mps2 * dt_s, lim.max_accel_mps2 * dt_s
    # going forward, slowing is braking; backwards (or from standstill), speeding up is not
    dv = clip(speed_cmd_mps - v0, -(brake if v0 > 0.0 else accel), brake if v0 < 0.0 else accel)
    v = v0 + dv
    if v0 > 0.0 > v or v0 < 0.0 < v:
        v = 0.0  # a change of direction stops first, for one tick
    v = clip(v, -lim.max_reverse_mps if lim.max_reverse_mps else 0.0, lim.max_speed_mps)
    rate = lim.max_steer_rate_radps * dt_s
    delta = clip(
        st.steer_rad + clip(steer_cmd_rad - st.steer_rad, -rate, rate),
        -lim.max_steer_rad,
        lim.max_steer_rad,
    )
    beta = slip_angle(delta)
    x = st.x_m + v * math.cos(st.yaw_rad + beta) * dt_s
    y = st.y_m + v * math.sin(st.yaw_rad + beta) * dt_s
    yaw = st.yaw_rad + v * math.sin(beta) / (lim.wheelbase_m / 2.0) * dt_s
    yaw = wrap_angle(yaw)
    return EgoDynState(x, y, yaw, v, delta, (v - st.speed_mps) / dt_s)
