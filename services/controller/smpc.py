"""SemanticMPC: one control step from (ego, objects, route, strategy), never raising.

This is the in-process API (no bus): the node calls it each tick, and the distillation
pipeline calls it to roll out closed loops with the world simulator. The solver is built once
in ``__init__``; a strategy only selects a template (theta = Gamma(s), Psi(s, P_nom)), i.e.
different parameter values. Fallback chain: a failed or over-budget solve uses the shifted
previous plan while it stays clear of the current predictions, and otherwise an emergency
stop at the vehicle's full brake. Before those, a failed solve is retried once from the other
start and, when a rescue solver is given (opt-in, e.g. IPOPT), once with that solver.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from services.controller.config import ControllerConfig, Template, load_config
from services.controller.model import BicycleModel
from services.controller.ocp import (
    Limits,
    OcpSolution,
    OcpSolver,
    OcpSpec,
    StageData,
    Theta,
    pack_params,
)
from services.controller.prediction import clear_of_obstacles, predict_obstacles, route_tracks
from services.controller.reference import Reference, build_reference
from services.controller.route import RouteGeometry
from shared.messages import ControlCommand, EgoState, ObjectList, Route, Strategy

log = logging.getLogger("eamp.controller.smpc")

FALLBACK_SHIFTED = "shifted_plan"
FALLBACK_STOP = "emergency_stop"
FALLBACK_RESCUE = "rescue_solver"  # the plan is the rescue solver's, not the primary's


@dataclass
class Plan:
    """A successful solve kept for warm starts and the shifted-plan fallback."""

    sim_time_s: float
    solution: OcpSolution


def shifted_states(sol: OcpSolution, age_s: float, dt_s: float, x0: np.ndarray) -> np.ndarray:
    """A plan's states ``age_s`` later on its own grid (held at its end), moved to start at
    ``x0``: the warm start and the shifted-plan fallback both read the old plan this way."""
    grid = np.arange(len(sol.states)) * dt_s
    states = np.stack([np.interp(age_s + grid, grid, sol.states[:, i]) for i in range(3)], axis=1)
    return states + (x0 - states[0])


def theta_of(template: Template) -> Theta:
    t = template.theta
    return Theta(t.w_s, t.w_u, t.lambda_eps, t.d_min_m, t.alpha_u)


class SemanticMPC:
    """The semantic MPC of the paper (sec. IV-B): build once, then ``make_step`` per tick."""

    def __init__(
        self,
        config: ControllerConfig | None = None,
        solver: str | None = None,
        rescue_solver: str | None = None,
        rescue_max_iter: int = 100,
    ) -> None:
        self.config = config or load_config()
        cfg = self.config
        lim = cfg.limits
        self.spec = OcpSpec(cfg.horizon, cfg.dt_s, cfg.n_obstacles)
        self.limits = Limits(
            speed_max_mps=lim.speed_max_mps,
            steer_max_rad=lim.steer_max_rad,
            accel_mps2=lim.accel_mps2,
            decel_mps2=lim.decel_mps2,
            steer_rate_radps=lim.steer_rate_radps,
            tick_dt_s=cfg.tick_dt_s,
        )
        self.solver_name = solver or cfg.solver
        # None (default): no wall-clock budget, so in-process rollouts are deterministic;
        # the node sets ``config.time_budget_ms`` in realtime mode
        self.time_budget_ms: float | None = None
        self.ocp = OcpSolver(self.spec, self.limits, self.solver_name, cfg.max_iter)
        # a second solver for a problem the first gave up on (None: none, as in the
        # distillation's rollouts, whose datasets were verified without one)
        self.rescue: OcpSolver | None = None
        if rescue_solver:
            self.rescue = OcpSolver(
                self.spec, self.limits, rescue_solver, rescue_max_iter, shared_nlp=self.ocp.nlp
            )
        self.rescue_ms_max = 0.0  # the slowest rescue solve so far (what a budget must hold)
        self._geom: RouteGeometry | None = None
        self._route_key: tuple[object, ...] | None = None
        self._route_obj: Route | None = None
        self.plan: Plan | None = None
        self.last_reference: Reference | None = None
        self.last_solution: OcpSolution | None = None
        self.last_params: np.ndarray | None = None
        self.last_theta: Theta | None = None
        self.last_obstacles: np.ndarray | None = None
        self._last_strategy: Strategy | None = None
        self._alt_guess: tuple[EgoState, Reference, np.ndarray, bool] | None = None

    @property
    def builds(self) -> int:
        """How many times the NLP solver was built (stays 1 across strategy switches)."""
        return self.ocp.builds

    def reset(self) -> None:
        """Forget the previous plan (new episode); the solver is kept."""
        self.plan = None
        self.last_reference = None
        self.last_solution = None
        self.last_params = None
        self.last_obstacles = None
        self._last_strategy = None

    # --- helpers -----------------------------------------------------------------------
    def geometry(self, route: Route) -> RouteGeometry:
        if self._geom is not None and route is self._route_obj:
            return self._geom
        key = (route.route_id, route.lane_width_m, hash(tuple(route.points)))
        if self._geom is None or key != self._route_key:
            self._geom = RouteGeometry(route)
            self._route_key = key
        self._route_obj = route
        return self._geom

    def _guess(
        self, ego: EgoState, ref: Reference, u_prev: np.ndarray, warm: bool = True
    ) -> np.ndarray:
        T, dt = self.spec.horizon, self.spec.dt_s
        x0 = np.array([ego.x_m, ego.y_m, ego.yaw_rad])
        plan = self.plan if warm else None
        age = None if plan is None else ego.sim_time_s - plan.sim_time_s
        if plan is not None and age is not None and 0.0 <= age <= 0.5 * T * dt:
            sol = plan.solution
            tq = age + np.arange(T) * dt
            ugrid = np.arange(T) * dt
            inputs = np.stack([np.interp(tq, ugrid, sol.inputs[:, i]) for i in range(2)], axis=1)
            states = shifted_states(sol, age, dt, x0)  # re-anchored on the measured state
            states[0] = x0
            return self.ocp.pack_guess(states, inputs, u_prev)
        # cold start: the reference itself, heading along the path
        d = np.diff(ref.p_ref, axis=0)
        yaw = np.concatenate([[ego.yaw_rad], np.unwrap(np.arctan2(d[:, 1], d[:, 0]))])
        moving = np.linalg.norm(d, axis=1) > 1e-3
        yaw[1:][~moving] = ego.yaw_rad
        states = np.column_stack([ref.p_ref, yaw])
        states[0] = x0
        return self.ocp.pack_guess(states, ref.u_ref[:T], u_prev)

    def _shifted_xy(self, ego: EgoState, plan: Plan, age: float) -> np.ndarray:
        """The old plan's positions from now on, at the prediction grid's times, started at
        the ego (the command follows its inputs from where the ego is), up to its end."""
        dt = self.spec.dt_s
        states = shifted_states(plan.solution, age, dt, np.array([ego.x_m, ego.y_m, ego.yaw_rad]))
        grid = np.arange(len(states)) * dt
        return states[grid <= grid[-1] - age, :2]

    def _fallback(
        self,
        ego: EgoState,
        status: str,
        solve_ms: float,
        strategy: Strategy | None,
        obstacles: np.ndarray | None = None,
    ) -> ControlCommand:
        plan = self.plan
        if plan is not None:
            age = ego.sim_time_s - plan.sim_time_s
            # the old plan did not see the objects since: it is only driven while it stays
            # clear of their current predictions (when there are none, as after an error,
            # it is driven as before)
            if 0.0 <= age <= self.config.plan_max_age_s and (
                obstacles is None or clear_of_obstacles(self._shifted_xy(ego, plan, age), obstacles)
            ):
                i = min(int(age / self.spec.dt_s), self.spec.horizon - 1)
                v, steer = plan.solution.inputs[i]
                return self._command(ego, v, steer, strategy, solve_ms, status, FALLBACK_SHIFTED)
        v = max(ego.speed_mps - self.config.emergency_decel_mps2 * self.config.tick_dt_s, 0.0)
        return self._command(ego, v, ego.steer_rad, strategy, solve_ms, status, FALLBACK_STOP)

    def _command(
        self,
        ego: EgoState,
        speed: float,
        steer: float,
        strategy: Strategy | None,
        solve_ms: float,
        status: str,
        fallback: str | None,
    ) -> ControlCommand:
        lim = self.limits
        speed, steer = float(speed), float(steer)
        speed = min(max(speed, 0.0), lim.speed_max_mps) if math.isfinite(speed) else 0.0
        steer = min(max(steer, -lim.steer_max_rad), lim.steer_max_rad)
        steer = steer if math.isfinite(steer) else 0.0
        return ControlCommand(
            sim_time_s=ego.sim_time_s,
            tick=ego.tick,
            speed_mps=speed,
            steer_rad=steer,
            active_strategy=strategy,
            solve_ms=max(float(solve_ms), 0.0),
            solver_status=status,
            fallback=fallback,
        )

    # --- the step ------------------------------------------------------------------------
    def prepare(
        self, ego: EgoState, objects: ObjectList, route: Route, strategy: Strategy | None
    ) -> tuple[np.ndarray, np.ndarray, Theta, Reference]:
        """Parameters, initial guess, theta and reference of one solve (pure numbers)."""
        cfg = self.config
        template = cfg.template(strategy)
        theta = theta_of(template)
        geom = self.geometry(route)
        objs = objects.objects
        # the ego and every object projected on the route in one pass
        xy = np.array([(ego.x_m, ego.y_m)] + [(o.x_m, o.y_m) for o in objs])
        s_m, lat_m = geom.project_many(xy)
        tracks = route_tracks(geom, objs, (s_m[1:], lat_m[1:]))
        ref = build_reference(
            geom,
            ego,
            tracks,
            template.path,
            horizon=self.spec.horizon,
            dt_s=self.spec.dt_s,
            speed_max_mps=self.limits.speed_max_mps,
            accel_mps2=self.limits.accel_mps2,
            steer_rate_radps=self.limits.steer_rate_radps,
            road_margin_m=cfg.road_margin_m,
            ego_sl=(float(s_m[0]), float(lat_m[0])),
        )
        obstacles = predict_obstacles(
            ego,
            objects.objects,
            self.spec.n_obstacles,
            self.spec.horizon,
            self.spec.dt_s,
            cfg.heading_margin_rad,
            road=(geom, tracks) if cfg.prediction == "road" else None,
        )
        self.last_obstacles = obstacles  # (what a fallback checks the old plan against)
        stages = StageData(
            p_ref=ref.p_ref,
            u_ref=ref.u_ref,
            centre=ref.centre,
            normal=ref.normal,
            left_m=ref.left_m,
            right_m=ref.right_m,
            obstacles=obstacles,
        )
        x0 = np.array([ego.x_m, ego.y_m, ego.yaw_rad])
        u_prev = np.array([max(ego.speed_mps, 0.0), ego.steer_rad])
        params = pack_params(self.spec, x0, u_prev, theta, stages, cfg.w_rate, ego.wheelbase_m)
        # a new strategy changes the problem a lot: start from its reference, not the old plan
        warm = strategy == self._last_strategy
        self._last_strategy = strategy
        guess = self._guess(ego, ref, u_prev, warm=warm)
        # the other start (cold after warm, shifted plan after cold) for one retry
        self._alt_guess = (ego, ref, u_prev, not warm) if (warm or self.plan) else None
        return params, guess, theta, ref

    def make_step(
        self,
        ego: EgoState,
        objects: ObjectList,
        route: Route,
        strategy: Strategy | None = None,
    ) -> ControlCommand:
        """Solve once and return the command for this tick (the plan's first input)."""
        try:
            self.last_obstacles = None
            params, guess, theta, ref = self.prepare(ego, objects, route, strategy)
            self.last_reference, self.last_params, self.last_theta = ref, params, theta
            sol = self.ocp.solve(params, guess, theta)
            budget = self.time_budget_ms
            retry_ok = (
                not sol.ok
                and self._alt_guess is not None
                and sol.status != "non_finite_input"
                and solve_fits(sol.solve_ms, 0.0, budget)
            )
            if retry_ok and self._alt_guess is not None:
                # one start can mislead the solver: retry once from the other one
                e, r, u, w = self._alt_guess
                retry = self.ocp.solve(params, self._guess(e, r, u, warm=w), theta)
                sol = replace(retry, **_spent(retry, sol))
            sol, rescued_from = self._rescue(params, guess, theta, sol, budget)
            self.last_solution = sol
        except Exception as exc:  # the loop never raises: stop instead
            log.exception("controller step failed")
            status = f"error: {type(exc).__name__}: {exc}"[:200]
            return self._fallback(ego, status, 0.0, strategy, self.last_obstacles)
        if not sol.ok:
            return self._fallback(
                ego, f"failed: {sol.status}", sol.solve_ms, strategy, self.last_obstacles
            )
        if budget is not None and sol.solve_ms > budget:
            return self._fallback(
                ego, "time_budget_exceeded", sol.solve_ms, strategy, self.last_obstacles
            )
        self.plan = Plan(ego.sim_time_s, sol)
        v, steer = sol.inputs[0]
        if rescued_from is not None:
            assert self.rescue is not None
            status = f"ok: {self.rescue.solver_name} after {self.solver_name} {rescued_from}"
            return self._command(ego, v, steer, strategy, sol.solve_ms, status, FALLBACK_RESCUE)
        return self._command(ego, v, steer, strategy, sol.solve_ms, "ok", None)

    def _rescue(
        self,
        params: np.ndarray,
        guess: np.ndarray,
        theta: Theta,
        sol: OcpSolution,
        budget: float | None,
    ) -> tuple[OcpSolution, str | None]:
        """A failed solve tried once with the rescue solver from the first start: (the
        solution, the primary's status when the rescue's plan is used, else None). Not for
        non-finite input (no solver can use it), nor when it would not fit the time budget
        (:func:`solve_fits`). A failed rescue keeps the primary's plan and names both
        statuses."""
        rescue = self.rescue
        if (
            rescue is None
            or sol.ok
            or sol.status == "non_finite_input"
            or not solve_fits(sol.solve_ms, self.rescue_ms_max, budget)
        ):
            return sol, None
        got = rescue.solve(params, guess, theta)
        self.rescue_ms_max = max(self.rescue_ms_max, got.solve_ms)
        total = _spent(got, sol)
        if got.ok:
            return replace(got, **total), sol.status
        why = f"{sol.status}; {rescue.solver_name}: {got.status}"
        return replace(sol, status=why, **total), None


def _spent(*solves: OcpSolution) -> dict[str, float | int]:
    """Time and iterations of several solves of one tick, summed (what the tick cost)."""
    return {
        "solve_ms": sum(x.solve_ms for x in solves),
        "cpu_ms": sum(x.cpu_ms for x in solves),
        "iterations": sum(x.iterations for x in solves),
    }


def solve_fits(spent_ms: float, slowest_ms: float, budget_ms: float | None) -> bool:
    """Whether another solve of this tick (the retry, the rescue) may start after
    ``spent_ms`` of failed ones: always without a budget (lockstep, in-process); with one,
    only while half of it is left and the slowest such solve so far (``slowest_ms``; 0 when
    not tracked) would still finish inside it. A solve that cannot finish in time would only
    delay the fallback that follows it."""
    if budget_ms is None:
        return True
    return 2.0 * spent_ms < budget_ms and spent_ms + slowest_ms < budget_ms


def simulate_step(ego: EgoState, cmd: ControlCommand, dt_s: float, tick: int) -> EgoState:
    """Advance an ego state by one tick under a command (bicycle model; tests and rollouts)."""
    model = BicycleModel(ego.wheelbase_m)
    x = model.step(
        np.array([ego.x_m, ego.y_m, ego.yaw_rad]), np.array([cmd.speed_mps, cmd.steer_rad]), dt_s
    )
    return ego.model_copy(
        update={
            "sim_time_s": ego.sim_time_s + dt_s,
            "tick": tick,
            "x_m": float(x[0]),
            "y_m": float(x[1]),
            "yaw_rad": float(x[2]),
            "accel_mps2": (cmd.speed_mps - ego.speed_mps) / dt_s,
            "speed_mps": cmd.speed_mps,
            "steer_rad": cmd.steer_rad,
        }
    )
