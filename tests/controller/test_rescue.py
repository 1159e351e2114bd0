"""The rescue solver: a solve the primary gives up on is tried once more with another one.

FATROP capped at 2 iterations stands in for a primary that gives up on a solvable problem
(as FATROP's 50 do on PCS keyframes 5012's overtake, docs/controller.md); everything is real.
"""

from __future__ import annotations

import math

import pytest

from services.controller.config import load_config
from services.controller.node import build_mpc
from services.controller.settings import ControllerSettings
from services.controller.smpc import FALLBACK_RESCUE, SemanticMPC, solve_fits
from services.controller.solvers import UnknownSolverError
from shared.messages import ObjectList
from tests.controller.canned import ego_at, obj, straight_route


def _capped(rescue: str | None, rescue_max_iter: int = 50) -> SemanticMPC:
    mpc = SemanticMPC(
        load_config(max_iter=2),
        solver="fatrop",
        rescue_solver=rescue,
        rescue_max_iter=rescue_max_iter,
    )
    mpc.time_budget_ms = None  # behaviour, not the machine's speed
    return mpc


@pytest.fixture(scope="module")
def rescued() -> SemanticMPC:
    return _capped("ipopt")


def _scene() -> ObjectList:
    return ObjectList(sim_time_s=0.0, tick=0, objects=[obj(1, 14.0, 0.4, vx_mps=1.0)])


def test_a_solve_the_primary_gives_up_on_is_driven_by_the_rescue_solvers_plan(rescued):
    rescued.reset()
    cmd = rescued.make_step(ego_at(speed_mps=3.0), _scene(), straight_route(), None)
    assert cmd.fallback == FALLBACK_RESCUE
    assert cmd.solver_status.startswith("ok: ipopt after fatrop ")
    assert rescued.plan is not None and rescued.plan.solution is rescued.last_solution
    assert rescued.rescue_ms_max > 0.0  # what a realtime budget is checked against next
    # the very command IPOPT alone gives from the same (first) start
    alone = SemanticMPC(solver="ipopt")
    alone.time_budget_ms = None
    ref = alone.make_step(ego_at(speed_mps=3.0), _scene(), straight_route(), None)
    assert ref.fallback is None and ref.solver_status == "ok"
    assert (cmd.speed_mps, cmd.steer_rad) == (ref.speed_mps, ref.steer_rad)
    # the rescue's plan warm-starts the next tick like any plan
    nxt = rescued.make_step(
        ego_at(x_m=0.15, speed_mps=cmd.speed_mps, t_s=0.05, tick=1), _scene(), straight_route()
    )
    assert nxt.tick == 1 and math.isfinite(nxt.speed_mps)


def test_without_a_rescue_the_same_solve_falls_back():
    mpc = _capped(None)
    cmd = mpc.make_step(ego_at(speed_mps=3.0), _scene(), straight_route(), None)
    assert mpc.rescue is None
    assert cmd.fallback == "emergency_stop"
    assert cmd.solver_status.startswith("failed: ") and "ipopt" not in cmd.solver_status


def test_a_failed_rescue_names_both_statuses_and_the_chain_goes_on():
    mpc = _capped("ipopt", rescue_max_iter=1)
    cmd = mpc.make_step(ego_at(speed_mps=3.0), _scene(), straight_route(), None)
    assert cmd.fallback == "emergency_stop"
    assert cmd.solver_status.startswith("failed: ") and "; ipopt: " in cmd.solver_status
    assert mpc.plan is None


def test_no_rescue_for_non_finite_input_or_without_half_the_budget_left(rescued):
    rescued.reset()
    bad = ego_at(speed_mps=3.0).model_copy(update={"x_m": math.nan})
    cmd = rescued.make_step(bad, _scene(), straight_route(), None)
    assert cmd.fallback == "emergency_stop" and "ipopt" not in cmd.solver_status
    rescued.reset()
    try:
        rescued.time_budget_ms = 1e-6  # no real solve is this fast (a budget, not a timing)
        late = rescued.make_step(ego_at(speed_mps=3.0), _scene(), straight_route(), None)
    finally:
        rescued.time_budget_ms = None
    assert late.fallback == "emergency_stop"
    assert late.solver_status.startswith("failed: ") and "ipopt" not in late.solver_status


def test_a_rescue_starts_only_when_it_can_still_finish_inside_the_budget():
    assert solve_fits(500.0, 900.0, None)  # lockstep: no budget, always
    assert solve_fits(10.0, 0.0, 45.0)  # none seen yet: half the budget left is enough
    assert not solve_fits(22.5, 0.0, 45.0)  # not half left
    assert solve_fits(10.0, 34.0, 45.0)
    assert not solve_fits(10.0, 35.0, 45.0)  # the slowest rescue so far would end late


def test_the_node_rescues_only_when_told_to(monkeypatch):
    assert ControllerSettings().rescue_solver is None  # opt-in (docs/controller.md says why)
    monkeypatch.setenv("EAMP_CONTROLLER_RESCUE_SOLVER", "ipopt")
    assert ControllerSettings().rescue_solver == "ipopt"
    for off in ("", "none", " None "):
        assert ControllerSettings(rescue_solver=off).rescue_solver is None
        monkeypatch.setenv("EAMP_CONTROLLER_RESCUE_SOLVER", off)
        assert ControllerSettings().rescue_solver is None
    monkeypatch.delenv("EAMP_CONTROLLER_RESCUE_SOLVER")
    mpc = build_mpc(ControllerSettings(solver="fatrop", rescue_solver="ipopt", rescue_max_iter=7))
    assert mpc.rescue is not None and mpc.rescue.solver_name == "ipopt"
    assert mpc.rescue.max_iter == 7 and mpc.rescue.nlp is mpc.ocp.nlp  # one problem, built once
    assert build_mpc(ControllerSettings(solver="fatrop", rescue_solver="")).rescue is None
    with pytest.raises(UnknownSolverError, match=r"'nope'.*fatrop.*ipopt"):
        build_mpc(ControllerSettings(solver="fatrop", rescue_solver="nope"))
