"""Ego kinematic bicycle against hand-computed steps."""

from __future__ import annotations

import math

import pytest

from services.world.dynamics import EgoDynState, EgoLimits, bicycle_step

LIM = EgoLimits()
DT = 0.05


def test_straight_step_matches_hand_computation():
    st = EgoDynState(0.0, 0.0, 0.0, speed_mps=2.0)
    out = bicycle_step(st, 2.0, 0.0, DT, LIM)
    assert out.x_m == pytest.approx(0.1)
    assert out.y_m == pytest.approx(0.0)
    assert out.yaw_rad == pytest.approx(0.0)


def test_steered_step_matches_hand_computation():
    st = EgoDynState(1.0, 2.0, 0.3, speed_mps=3.0, steer_rad=0.2)
    out = bicycle_step(st, 3.0, 0.2, DT, LIM)
    beta = math.atan(math.tan(0.2) / 2)
    assert out.x_m == pytest.approx(1.0 + 3.0 * math.cos(0.3 + beta) * DT)
    assert out.y_m == pytest.approx(2.0 + 3.0 * math.sin(0.3 + beta) * DT)
    assert out.yaw_rad == pytest.approx(0.3 + 3.0 * math.sin(beta) / (LIM.wheelbase_m / 2) * DT)


def test_acceleration_and_braking_are_rate_limited():
    st = EgoDynState(0, 0, 0, speed_mps=1.0)
    up = bicycle_step(st, 5.0, 0.0, DT, LIM)
    assert up.speed_mps == pytest.approx(1.0 + LIM.max_accel_mps2 * DT)
    down = bicycle_step(EgoDynState(0, 0, 0, speed_mps=4.0), 0.0, 0.0, DT, LIM)
    assert down.speed_mps == pytest.approx(4.0 - LIM.max_brake_mps2 * DT)
    assert down.accel_mps2 == pytest.approx(-LIM.max_brake_mps2)


def test_speed_and_steer_limits():
    fast = EgoDynState(0, 0, 0, speed_mps=LIM.max_speed_mps)
    assert bicycle_step(fast, 99.0, 0.0, DT, LIM).speed_mps == LIM.max_speed_mps
    # reverse: from standstill at the acceleration limit, never faster than max_reverse_mps
    back = bicycle_step(EgoDynState(0, 0, 0), -3.0, 0.0, DT, LIM)
    assert back.speed_mps == pytest.approx(-LIM.max_accel_mps2 * DT) and back.x_m < 0.0
    fast_back = EgoDynState(0, 0, 0, speed_mps=-LIM.max_reverse_mps)
    assert bicycle_step(fast_back, -3.0, 0.0, DT, LIM).speed_mps == -LIM.max_reverse_mps
    # a command of the other direction stops first (forward and backward), braking
    assert bicycle_step(EgoDynState(0, 0, 0, speed_mps=0.2), -1.0, 0.0, DT, LIM).speed_mps == 0.0
    slow_back = bicycle_step(EgoDynState(0, 0, 0, speed_mps=-0.5), 0.0, 0.0, DT, LIM)
    assert slow_back.speed_mps == pytest.approx(-0.5 + LIM.max_brake_mps2 * DT)  # the brake
    no_reverse = LIM.model_copy(update={"max_reverse_mps": 0.0})
    assert bicycle_step(EgoDynState(0, 0, 0), -3.0, 0.0, DT, no_reverse).speed_mps == 0.0
    st = EgoDynState(0, 0, 0, speed_mps=1.0, steer_rad=LIM.max_steer_rad)
    assert bicycle_step(st, 1.0, 1.4, DT, LIM).steer_rad == LIM.max_steer_rad


def test_steering_rate_limit():
    st = EgoDynState(0, 0, 0, speed_mps=1.0)
    out = bicycle_step(st, 1.0, 0.5, DT, LIM)
    assert out.steer_rad == pytest.approx(LIM.max_steer_rate_radps * DT)


def test_non_finite_command_brakes_and_holds_steering():
    st = EgoDynState(0, 0, 0, speed_mps=2.0, steer_rad=0.1)
    out = bicycle_step(st, float("nan"), 0.3, DT, LIM)
    assert out.speed_mps < 2.0
    assert out.steer_rad == pytest.approx(0.1)


def test_circle_radius_matches_bicycle_geometry():
    # at constant steer, yaw rate = v sin(beta) / (L/2) -> radius R = (L/2) / sin(beta)
    delta = 0.3
    st = EgoDynState(0, 0, 0, speed_mps=1.0, steer_rad=delta)
    for _ in range(200):
        st = bicycle_step(st, 1.0, delta, DT, LIM)
    beta = math.atan(math.tan(delta) / 2)
    expected = 1.0 * math.sin(beta) / (LIM.wheelbase_m / 2) * 200 * DT
    assert math.atan2(math.sin(st.yaw_rad), math.cos(st.yaw_rad)) == pytest.approx(
        math.atan2(math.sin(expected), math.cos(expected)), abs=1e-9
    )


def test_forward_motion_is_bit_for_bit_what_it_was_before_reversing_existed() -> None:
    """Every speed and command >= 0 (all the SMPC sends) gives the floats of the formula
    before 2026-12-22, ``clip(v + clip(cmd - v, -brake dt, accel dt), 0, v_max)``."""

    def before(v: float, cmd: float) -> float:
        dv = min(max(cmd - v, -LIM.max_brake_mps2 * DT), LIM.max_accel_mps2 * DT)
        return min(max(v + dv, 0.0), LIM.max_speed_mps)

    values = [0.0, -0.0, 5e-324, 1e-17, 0.0008, 0.05, 0.1, 0.3, 0.30000000000000004, 3.0, 6.0, 99.0]
    for v in values:
        for cmd in values:
            got = bicycle_step(EgoDynState(0, 0, 0, speed_mps=v), cmd, 0.0, DT, LIM).speed_mps
            assert got.hex() == before(v, cmd).hex(), (v, cmd)
