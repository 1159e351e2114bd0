"""Fallback chain: infeasible or over-budget solves give a flagged command, never an exception."""

from __future__ import annotations

import math

import pytest

from services.controller.config import load_config
from services.controller.smpc import SemanticMPC
from services.world.dynamics import EgoLimits
from shared.messages import ObjectClass, ObjectList, Strategy
from tests.controller.canned import ego_at, obj, straight_route


def _objects(t_s: float, *objs) -> ObjectList:
    return ObjectList(sim_time_s=t_s, tick=0, objects=list(objs))


def test_infeasible_situation_without_a_plan_brakes_at_the_configured_limit(mpc: SemanticMPC):
    mpc.reset()
    ego = ego_at(speed_mps=4.0)
    # a wall of static objects on top of and all around the ego: no feasible plan exists
    wall = [
        obj(i, x, y, cls=ObjectClass.UNKNOWN, length_m=3.0, width_m=3.0)
        for i, (x, y) in enumerate([(0.5, 0.0), (3.0, 0.0), (3.0, 2.0), (3.0, -2.0)])
    ]
    cmd = mpc.make_step(ego, _objects(0.0, *wall), straight_route(), Strategy.CRUISE)
    assert cmd.fallback == "emergency_stop"
    assert cmd.solver_status != "ok"
    decel = mpc.config.emergency_decel_mps2
    assert cmd.speed_mps == pytest.approx(4.0 - decel * mpc.config.tick_dt_s)  # one tick of it
    assert cmd.active_strategy == Strategy.CRUISE


def test_a_failed_solve_after_a_good_plan_drives_the_shifted_plan_while_it_is_clear(
    mpc: SemanticMPC,
):
    mpc.reset()
    route = straight_route()
    ok = mpc.make_step(ego_at(speed_mps=4.0), _objects(0.0), route, None)
    assert ok.fallback is None and ok.solver_status == "ok"
    ego = ego_at(x_m=0.2, speed_mps=ok.speed_mps, t_s=0.05, tick=1)
    # beside the road, off the old plan's path: this solve fails on the time budget alone
    aside = obj(1, 10.0, 8.0, cls=ObjectClass.UNKNOWN, length_m=1.0, width_m=1.0)
    budget = mpc.time_budget_ms
    old = ego.model_copy(update={"sim_time_s": 5.0, "tick": 100})
    try:
        mpc.time_budget_ms = 1e-6  # no real solve is this fast (a budget, not a timing)
        cmd = mpc.make_step(ego, _objects(0.05, aside), route, None)
        # once the old plan is too old, the chain ends in an emergency stop
        too_old = mpc.make_step(old, _objects(5.0, aside), route, None)
    finally:
        mpc.time_budget_ms = budget
    assert cmd.fallback == "shifted_plan"
    assert cmd.solver_status == "time_budget_exceeded"
    assert cmd.tick == 1
    assert cmd.speed_mps == pytest.approx(ok.speed_mps, abs=0.5)  # the plan's input, not a stop
    assert too_old.fallback == "emergency_stop"


def test_a_failed_solve_does_not_drive_the_old_plan_into_an_object_it_did_not_see(
    mpc: SemanticMPC,
):
    """The old plan was made before the object appeared on its path: braking, not the plan."""
    mpc.reset()
    route = straight_route()
    ok = mpc.make_step(ego_at(speed_mps=4.0), _objects(0.0), route, None)
    assert ok.fallback is None
    ego = ego_at(x_m=0.2, speed_mps=ok.speed_mps, t_s=0.05, tick=1)
    blocker = obj(1, 0.2, 0.0, cls=ObjectClass.UNKNOWN, length_m=3.0, width_m=3.0)
    cmd = mpc.make_step(ego, _objects(0.05, blocker), route, None)
    assert cmd.solver_status.startswith("failed")
    assert cmd.fallback == "emergency_stop"
    decel = mpc.config.emergency_decel_mps2
    assert cmd.speed_mps == pytest.approx(ego.speed_mps - decel * mpc.config.tick_dt_s)


def test_time_budget_exceeded_is_a_fallback(mpc: SemanticMPC):
    mpc.reset()
    budget = mpc.time_budget_ms
    try:
        mpc.time_budget_ms = 1e-6  # no real solve is this fast (a budget, not a timing)
        cmd = mpc.make_step(ego_at(speed_mps=3.0), _objects(0.0), straight_route(), None)
    finally:
        mpc.time_budget_ms = budget
    assert cmd.solver_status == "time_budget_exceeded"
    assert cmd.fallback == "emergency_stop"
    assert cmd.solve_ms > 0.0


def test_garbage_state_never_raises(mpc: SemanticMPC):
    mpc.reset()
    ego = ego_at(speed_mps=3.0).model_copy(update={"x_m": math.nan})
    cmd = mpc.make_step(ego, _objects(0.0), straight_route(), None)
    assert cmd.fallback == "emergency_stop"
    assert cmd.solver_status != "ok"
    assert math.isfinite(cmd.speed_mps) and math.isfinite(cmd.steer_rad)


def test_clear_of_obstacles_judges_the_future_rows_against_the_ellipses():
    import numpy as np

    from services.controller.prediction import clear_of_obstacles

    # one object at (5, 0), heading +x, semi-axes 2 (along) and 1 (across), not moving
    obstacles = np.tile(np.array([5.0, 0.0, 1.0, 0.0, 2.0, 1.0]), (3, 1, 1))
    assert not clear_of_obstacles(np.array([[0.0, 0.0], [4.0, 0.0]]), obstacles)
    assert clear_of_obstacles(np.array([[0.0, 0.0], [4.0, 1.5]]), obstacles)
    assert not clear_of_obstacles(np.array([[0.0, 0.0], [0.0, 0.0], [5.0, 0.9]]), obstacles)
    assert clear_of_obstacles(np.array([[5.0, 0.0], [8.0, 0.0]]), obstacles)  # now: not judged


def test_the_shipped_emergency_stop_brakes_at_the_simulated_vehicles_limit():
    # softer, it hit a jaywalker (logistics-hard seed 26, OCP; docs/controller.md)
    assert load_config().emergency_decel_mps2 == EgoLimits().max_brake_mps2
