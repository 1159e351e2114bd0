"""``eamp bench mpc``: solve-time figures of the SMPC against a plain Opti + IPOPT baseline.

A fixed, seeded closed loop (straight two-lane road, 8 moving obstacles respawned around the
ego, strategies cycled every 50 ticks) produces the solve sequence. The baseline solves the
very same parameter vectors with a straightforward ``casadi.Opti`` + IPOPT formulation of the
same problem. Heavy imports stay inside functions so ``eamp --help`` is fast.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    import casadi as ca
    import numpy as np

    from services.controller.ocp import Theta
    from services.controller.smpc import SemanticMPC

CYCLE = [None, "cruise", "follow", "nudge", "overtake", "yield"]
# the compiled FATROP: its first build on a machine compiles for ~15-60 s, later builds load the
# cached object (see jit.jit_cache_dir); without a C compiler it falls back to ``fatrop``
BENCH_SOLVER: str | None = None  # None: the controller config's solver (what the node runs)


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _route():
    from shared.messages import Route, RoutePoint

    pts = [
        RoutePoint(x_m=5.0 * i, y_m=0.0, left_bound_m=5.25, right_bound_m=1.75, speed_limit_mps=6.0)
        for i in range(241)
    ]
    return Route(sim_time_s=0.0, route_id="bench-straight", lane_width_m=3.5, points=pts)


def run_sequence(seed: int = 0, solves: int = 500, solver: str | None = None) -> dict:
    """Closed loop with our solver; returns timings and the recorded problems."""
    import numpy as np

    from services.controller.smpc import SemanticMPC, simulate_step
    from shared.messages import EgoState, ObjectClass, ObjectList, Strategy, TrackedObject

    rng = np.random.default_rng(seed)
    mpc = SemanticMPC(solver=solver)
    mpc.time_budget_ms = None  # measure, do not cut
    route = _route()
    dt = mpc.config.tick_dt_s
    ego = EgoState(sim_time_s=0.0, tick=0, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=4.0)

    def spawn(i: int, x_ref: float) -> TrackedObject:
        cls = [ObjectClass.CAR, ObjectClass.PEDESTRIAN, ObjectClass.TWO_WHEELER][i % 3]
        size = {
            ObjectClass.CAR: (4.0, 1.8),
            ObjectClass.PEDESTRIAN: (0.5, 0.5),
            ObjectClass.TWO_WHEELER: (1.8, 0.7),
        }[cls]
        x = x_ref + rng.uniform(15.0, 70.0)
        y = rng.uniform(-7.0, 9.0)
        vx = rng.uniform(-3.0, 3.0) if cls != ObjectClass.PEDESTRIAN else rng.uniform(-0.5, 0.5)
        vy = -np.sign(y - 1.75) * rng.uniform(0.2, 1.2)
        yaw = float(np.arctan2(vy, vx))
        return TrackedObject(
            id=i,
            cls=cls,
            x_m=float(x),
            y_m=float(y),
            yaw_rad=yaw,
            vx_mps=float(vx),
            vy_mps=float(vy),
            length_m=size[0],
            width_m=size[1],
            confidence=1.0,
        )

    objects = [spawn(i, 0.0) for i in range(8)]
    records, solve_ms, step_ms, statuses = [], [], [], []
    cpu_ms: list[float] = []
    step_cpu_ms: list[float] = []
    iters: list[int] = []
    for k in range(solves):
        ego = ego.model_copy(update={"tick": k, "sim_time_s": k * dt})
        name = CYCLE[(k // 50) % len(CYCLE)]
        strategy = None if name is None else Strategy(name)
        # the inputs arrive parsed (as from the bus); the timed region is make_step alone
        perceived = ObjectList(sim_time_s=ego.sim_time_s, tick=k, objects=objects)
        t0, c0 = time.perf_counter(), time.thread_time()
        cmd = mpc.make_step(ego, perceived, route, strategy)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        step_cpu_ms.append((time.thread_time() - c0) * 1e3)
        solve_ms.append(cmd.solve_ms)
        statuses.append((cmd.solver_status, cmd.fallback))
        if mpc.last_solution is not None:
            cpu_ms.append(mpc.last_solution.cpu_ms)
            iters.append(mpc.last_solution.iterations)
        if mpc.last_params is not None and mpc.last_theta is not None:
            records.append((mpc.last_params.copy(), mpc.last_theta))
        ego = simulate_step(ego, cmd, dt, k + 1)
        moved = []
        for o in objects:
            o = o.model_copy(update={"x_m": o.x_m + o.vx_mps * dt, "y_m": o.y_m + o.vy_mps * dt})
            far = o.x_m < ego.x_m - 15.0 or o.x_m > ego.x_m + 90.0 or abs(o.y_m) > 12.0
            moved.append(spawn(o.id, ego.x_m) if far else o)
        objects = moved
        if k % 100 == 0:
            _progress(f"  ours: {k}/{solves} solves")
    return {
        "mpc": mpc,
        "records": records,
        "solve_ms": solve_ms,
        "step_ms": step_ms,
        "statuses": statuses,
        "cpu_ms": cpu_ms,
        "step_cpu_ms": step_cpu_ms,
        "iters": iters,
    }


def build_opti_baseline(mpc: SemanticMPC) -> tuple[ca.Opti, ca.MX, ca.MX, ca.MX, ca.MX]:
    """A straightforward Opti + IPOPT formulation of the same OCP (same parameter vector)."""
    import casadi as ca

    from services.controller.ocp import GLOBAL_FIELDS, OBST_FIELDS, STAGE_FIELDS

    spec, lim = mpc.spec, mpc.limits
    T, N, dt = spec.horizon, spec.n_obstacles, spec.dt_s
    opti = ca.Opti()
    X = opti.variable(3, T + 1)
    U = opti.variable(2, T)
    E = opti.variable(1, T)
    P = opti.parameter(spec.n_params)
    x0, u_prev = P[0:3], P[3:5]
    w_s, w_u, lam, d_min, alpha = P[5], P[6], P[7], P[8], P[9]
    w_rate, wb = P[10], P[11]
    S = ca.reshape(P[GLOBAL_FIELDS:], spec.n_stage_params, T + 1)

    def f(x, u):
        return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[0] / wb * ca.tan(u[1]))

    J = 0
    opti.subject_to(X[:, 0] == x0)
    for k in range(T):
        x, u, e = X[:, k], U[:, k], E[0, k]
        mid = x + 0.5 * dt * f(x, u)
        opti.subject_to(X[:, k + 1] == x + dt * f(mid, u))
        prev = u_prev if k == 0 else U[:, k - 1]
        rdt = lim.tick_dt_s if k == 0 else dt
        opti.subject_to(opti.bounded(-lim.decel_mps2 * rdt, u[0] - prev[0], lim.accel_mps2 * rdt))
        opti.subject_to(
            opti.bounded(-lim.steer_rate_radps * rdt, u[1] - prev[1], lim.steer_rate_radps * rdt)
        )
        opti.subject_to(opti.bounded(0, u[0], lim.speed_max_mps))
        opti.subject_to(opti.bounded(-lim.steer_max_rad, u[1], lim.steer_max_rad))
        opti.subject_to(opti.bounded(0, e, d_min))
        col = S[:, k]
        if k >= 1:
            lat = ca.dot(col[6:8], x[0:2] - col[4:6])
            opti.subject_to(lat <= col[8])
            opti.subject_to(-lat <= col[9])
            m = d_min - e
            for j in range(N):
                o = col[STAGE_FIELDS + OBST_FIELDS * j : STAGE_FIELDS + OBST_FIELDS * (j + 1)]
                dx, dy = x[0] - o[0], x[1] - o[1]
                lx = o[2] * dx + o[3] * dy
                ly = -o[3] * dx + o[2] * dy
                opti.subject_to((lx / (o[4] + m)) ** 2 + (ly / (o[5] + m)) ** 2 >= 1)
        J += w_s * ca.sumsqr(x[0:2] - col[0:2]) + w_u * ca.sumsqr(u - alpha * col[2:4])
        J += lam * e + w_rate * ca.sumsqr(u - prev)
    colT = S[:, T]
    latT = ca.dot(colT[6:8], X[0:2, T] - colT[4:6])
    opti.subject_to(latT <= colT[8])
    opti.subject_to(-latT <= colT[9])
    J += w_s * ca.sumsqr(X[0:2, T] - colT[0:2])
    opti.minimize(J)
    opti.solver(
        "ipopt",
        {"print_time": False},
        {"print_level": 0, "sb": "yes", "max_iter": 100, "tol": 1e-4},
    )
    return opti, X, U, E, P


def run_baseline(
    mpc: SemanticMPC, records: Sequence[tuple[np.ndarray, Theta]], progress_every: int = 100
) -> dict:
    import numpy as np

    opti, X, U, _E, P = build_opti_baseline(mpc)
    T = mpc.spec.horizon
    times, cpu, fails = [], [], 0
    prev = None
    for i, (params, _theta) in enumerate(records):
        opti.set_value(P, params)
        if prev is None:
            x0 = params[0:3]
            opti.set_initial(X, np.tile(x0[:, None], (1, T + 1)))
            opti.set_initial(U, np.tile(params[3:5][:, None], (1, T)))
        else:
            opti.set_initial(X, prev[0])
            opti.set_initial(U, prev[1])
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            sol = opti.solve()
            ok = True
        except RuntimeError:
            sol, ok = None, False
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
        if ok:
            prev = (sol.value(X), sol.value(U))
        else:
            fails += 1
            prev = None
        if i % progress_every == 0:
            _progress(f"  baseline: {i}/{len(records)} solves")
    return {"times": times, "cpu": cpu, "failures": fails}


def bench_mpc(
    json: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    solves: int = typer.Option(500, min=10, help="number of closed-loop solves"),
    seed: int = typer.Option(0, min=0, help="seed of the obstacle sequence"),
    solver: str = typer.Option(
        None,
        help="solver name (default: the controller config's, fatrop_jit: compiled once "
        "and cached on disk)",
    ),
    baseline: bool = typer.Option(True, help="also time the Opti + IPOPT baseline"),
) -> None:
    """SMPC per-tick time over a seeded closed loop with 8 moving obstacles, vs Opti + IPOPT.

    `p50_ms`/`p95_ms`/`max_ms` time the whole `SemanticMPC.make_step` (the controller's
    cost per tick); `solver_*` is the nlpsol call alone and `overhead_*` the rest.
    """
    import numpy as np

    if solver is None:
        from services.controller.config import load_config

        solver = BENCH_SOLVER or load_config().solver
    _progress(f"bench mpc: {solves} solves, seed {seed}, solver {solver}")
    run = run_sequence(seed, solves, solver)
    mpc = run["mpc"]
    step = np.array(run["step_ms"])
    ms = np.array(run["solve_ms"])
    fallbacks = sum(1 for _s, fb in run["statuses"] if fb is not None)

    def pct(a: np.ndarray, q: float) -> float:
        return round(float(np.percentile(a, q)), 3)

    out: dict[str, object] = {
        "solver": mpc.solver_name,
        "compiled": mpc.ocp.compiled,
        "solves": len(step),
        "seed": seed,
        "horizon": mpc.spec.horizon,
        "dt_s": mpc.spec.dt_s,
        "n_obstacles": mpc.spec.n_obstacles,
        "timed": "whole make_step: reference, prediction, parameters, warm start, solve, "
        "feasibility check, command",
        "p50_ms": pct(step, 50),
        "p95_ms": pct(step, 95),
        "max_ms": round(float(step.max()), 3),
        "mean_ms": round(float(step.mean()), 3),
        "solver_p50_ms": pct(ms, 50),
        "solver_p95_ms": pct(ms, 95),
        "solver_max_ms": round(float(ms.max()), 3),
        "overhead_p50_ms": pct(step - ms, 50),
        "overhead_p95_ms": pct(step - ms, 95),
        "cpu_p50_ms": pct(np.array(run["step_cpu_ms"]), 50),
        "cpu_p95_ms": pct(np.array(run["step_cpu_ms"]), 95),
        "solver_cpu_p50_ms": pct(np.array(run["cpu_ms"]), 50),
        "iters_p50": float(np.percentile(run["iters"], 50)),
        "iters_p95": float(np.percentile(run["iters"], 95)),
        "failed_solves": sum(1 for s, _fb in run["statuses"] if s != "ok"),
        "fallbacks": fallbacks,
        "solver_builds": mpc.builds,
    }
    if baseline:
        base = run_baseline(mpc, run["records"])
        bt = np.array(base["times"])
        out["baseline"] = "casadi.Opti + ipopt (same problem, same parameters)"
        out["baseline_p50_ms"] = round(float(np.percentile(bt, 50)), 3)
        out["baseline_p95_ms"] = round(float(np.percentile(bt, 95)), 3)
        out["baseline_cpu_p50_ms"] = round(float(np.percentile(base["cpu"], 50)), 3)
        out["baseline_failures"] = base["failures"]
        # ours: the whole make_step; the baseline: opti.solve() alone (favours the baseline)
        out["speedup"] = round(float(np.percentile(bt, 50) / np.percentile(step, 50)), 2)
        out["cpu_speedup"] = round(
            float(np.percentile(base["cpu"], 50) / np.percentile(run["step_cpu_ms"], 50)), 2
        )
    out["note"] = (
        "wall-clock figures depend on machine load; cpu_* is the thread's CPU time;"
        " speedup = baseline opti.solve() p50 / our whole make_step p50;"
        " solver_builds counts the nlpsol objects made in this process (1 also when the"
        " compiled code came from the disk cache; strategy switches must not add any)"
    )
    from eamp.figures import print_figures

    print_figures("eamp bench mpc", out, json)
