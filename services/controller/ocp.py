"""The optimal-control problem of the SMPC (paper eq. 2-4), built once as a CasADi ``nlpsol``.

Everything that changes between ticks is a solver parameter: the current state, the previous
input, theta = [w_s, w_u, lambda_eps, d_min, alpha_u], the reference path and inputs, the road
corridor and the predicted obstacles. A strategy switch therefore only changes numbers.

Decision variables are ordered stage by stage, ``z_0, w_0, z_1, w_1, ..., z_T`` with
``z_k = [x, y, yaw, v_prev, delta_prev]`` (the bicycle state plus the previous input, which
turns the rate limits into stage-wise constraints) and ``w_k = [v, delta, eps]``. Constraints
follow the same order (dynamics, then that stage's path constraints), the structure FATROP's
``structure_detection`` expects; every other solver accepts the same NLP.

The solvers of that NLP are :mod:`services.controller.solvers` (the registry) and, compiled,
:mod:`services.controller.jit`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import InitVar, dataclass, field
from typing import Any

import numpy as np

# what lived here before services.controller.solvers and .jit existed stays importable from
# here (a plug-in may register its solver so, or point the cache elsewhere)
from services.controller.jit import JIT_CACHE_ENV, jit_cache_dir
from services.controller.model import NU, NX, BicycleModel
from services.controller.solvers import (
    SOLVERS,
    SolverFactory,
    UnknownSolverError,
    fatrop_jit_solver,
    fatrop_solver,
    ipopt_jit_solver,
    ipopt_solver,
    make_solver,
    register_solver,
)

NZ = NX + NU  # stage state: bicycle state + previous input
NW = NU + 1  # stage control: input + slack
OBST_FIELDS = 6  # x_m, y_m, cos(yaw), sin(yaw), semi-axis along, semi-axis across (ego included)
STAGE_FIELDS = 10  # p_ref(2), u_ref(2), road centre(2), road normal(2), left, right
GLOBAL_FIELDS = 12  # x0(3), u_prev(2), theta(5), w_rate, wheelbase
FAR_M = 1.0e3  # where padding obstacles live, relative to the ego


@dataclass(frozen=True)
class OcpSpec:
    """Shape of the problem: fixed at build time."""

    horizon: int = 18
    dt_s: float = 0.3
    n_obstacles: int = 8

    @property
    def n_stage_params(self) -> int:
        return STAGE_FIELDS + OBST_FIELDS * self.n_obstacles

    @property
    def n_params(self) -> int:
        return GLOBAL_FIELDS + (self.horizon + 1) * self.n_stage_params

    @property
    def n_vars(self) -> int:
        return (self.horizon + 1) * NZ + self.horizon * NW


@dataclass(frozen=True)
class Limits:
    """Input bounds and rate limits; the first stage uses the control tick for its rate."""

    speed_max_mps: float = 8.0
    steer_max_rad: float = 0.5
    accel_mps2: float = 2.0
    decel_mps2: float = 4.0
    steer_rate_radps: float = 0.8
    tick_dt_s: float = 0.05


@dataclass
class StageData:
    """Per-stage numbers of one solve (arrays with ``horizon + 1`` rows)."""

    p_ref: np.ndarray  # (T+1, 2)
    u_ref: np.ndarray  # (T+1, 2)
    centre: np.ndarray  # (T+1, 2) route centre at the reference arc length
    normal: np.ndarray  # (T+1, 2) unit left normal of the route there
    left_m: np.ndarray  # (T+1,) allowed lateral offset to the left (already shrunk by the ego)
    right_m: np.ndarray  # (T+1,) allowed lateral offset to the right (positive number)
    obstacles: np.ndarray  # (T+1, N, 6)


@dataclass(frozen=True)
class Theta:
    """theta = [w_s, w_u, lambda_eps, d_min, alpha_u] (paper eq. 2)."""

    w_s: float
    w_u: float
    lambda_eps: float
    d_min_m: float
    alpha_u: float

    def as_array(self) -> np.ndarray:
        return np.array([self.w_s, self.w_u, self.lambda_eps, self.d_min_m, self.alpha_u])


def pack_params(
    spec: OcpSpec,
    x0: np.ndarray,
    u_prev: np.ndarray,
    theta: Theta,
    stages: StageData,
    w_rate: float,
    wheelbase_m: float,
) -> np.ndarray:
    """Flatten one solve's numbers into the parameter vector, in the layout of :func:`build_nlp`."""
    glob = np.concatenate([x0, u_prev, theta.as_array(), [w_rate, wheelbase_m]])
    per = np.concatenate(
        [
            stages.p_ref,
            stages.u_ref,
            stages.centre,
            stages.normal,
            stages.left_m[:, None],
            stages.right_m[:, None],
            stages.obstacles.reshape(spec.horizon + 1, -1),
        ],
        axis=1,
    )
    assert per.shape == (spec.horizon + 1, spec.n_stage_params), per.shape
    return np.concatenate([glob, per.reshape(-1)])


@dataclass
class Nlp:
    """The symbolic problem and its bookkeeping, shared by every solver."""

    spec: OcpSpec
    problem: dict[str, Any]
    equality: list[bool]
    n_g: int
    rate_rows: list[int]  # index of the first of the two rate rows of each stage
    road_rows: list[int]
    obstacle_rows: list[int]


def build_nlp(spec: OcpSpec, model: BicycleModel | None = None) -> Nlp:
    """Build the SX problem once; parameters carry every per-tick number."""
    import casadi as ca

    model = model or BicycleModel()
    T, N = spec.horizon, spec.n_obstacles
    F = model.casadi_step(spec.dt_s)
    P = ca.SX.sym("p", spec.n_params)
    x0 = P[0:3]
    u_prev = P[3:5]
    w_s, w_u, lam, d_min, alpha = (P[5 + i] for i in range(5))
    w_rate = P[10]
    wheelbase = P[11]
    S = ca.reshape(P[GLOBAL_FIELDS:], spec.n_stage_params, T + 1)  # column k = stage k

    Z = [ca.SX.sym(f"z{k}", NZ) for k in range(T + 1)]
    W = [ca.SX.sym(f"w{k}", NW) for k in range(T)]
    xs: list[Any] = []
    for k in range(T):
        xs += [Z[k], W[k]]
    xs.append(Z[T])

    g: list[Any] = []
    eq: list[bool] = []
    rate_rows: list[int] = []
    road_rows: list[int] = []
    obst_rows: list[int] = []
    n = 0

    def add(expr: Any, is_eq: bool, rows: list[int] | None = None) -> None:
        nonlocal n
        if rows is not None:
            rows.append(n)
        g.append(expr)
        eq.extend([is_eq] * expr.numel())
        n += expr.numel()

    def road(k: int) -> Any:
        col = S[:, k]
        lat = ca.dot(col[6:8], Z[k][0:2] - col[4:6])
        return ca.vertcat(lat - col[8], -lat - col[9])  # both <= 0

    f = 0
    for k in range(T):
        col = S[:, k]
        z, w = Z[k], W[k]
        u = w[0:2]
        add(Z[k + 1] - ca.vertcat(F(z[0:3], u, wheelbase), u), True)
        if k == 0:
            add(z - ca.vertcat(x0, u_prev), True)
        add(u - z[3:5], False, rate_rows)
        if k >= 1:
            add(road(k), False, road_rows)
            m = d_min - w[2]
            hs = []
            for j in range(N):
                o = col[STAGE_FIELDS + OBST_FIELDS * j : STAGE_FIELDS + OBST_FIELDS * (j + 1)]
                dx, dy = z[0] - o[0], z[1] - o[1]
                lx = o[2] * dx + o[3] * dy
                ly = -o[3] * dx + o[2] * dy
                hs.append(ca.sqrt((lx / (o[4] + m)) ** 2 + (ly / (o[5] + m)) ** 2 + 1e-9) - 1)
            add(ca.vertcat(*hs), False, obst_rows)
        f += w_s * ca.sumsqr(z[0:2] - col[0:2])
        f += w_u * ca.sumsqr(u - alpha * col[2:4])
        f += lam * w[2]
        f += w_rate * ca.sumsqr(u - z[3:5])
    add(road(T), False, road_rows)
    f += w_s * ca.sumsqr(Z[T][0:2] - S[0:2, T])

    problem = {"x": ca.vertcat(*xs), "p": P, "f": f, "g": ca.vertcat(*g)}
    return Nlp(spec, problem, eq, n, rate_rows, road_rows, obst_rows)


@dataclass
class OcpSolution:
    """One solve: success flag, solver status text, the plan and timing."""

    ok: bool
    status: str
    states: np.ndarray  # (T+1, 3)
    inputs: np.ndarray  # (T, 2)
    slack: np.ndarray  # (T,)
    w: np.ndarray  # raw decision vector (for warm starts)
    solve_ms: float
    iterations: int = 0
    cpu_ms: float = 0.0  # CPU time of this thread (less sensitive to other processes' load)


@dataclass
class OcpSolver:
    """The problem and one solver built once; :meth:`solve` is a call with numbers."""

    spec: OcpSpec = field(default_factory=OcpSpec)
    limits: Limits = field(default_factory=Limits)
    solver_name: str = "fatrop"
    max_iter: int = 50
    model: BicycleModel = field(default_factory=BicycleModel)
    builds: int = 0  # how many times the NLP solver was built (a strategy switch must not)
    # an already built problem of this spec and model (a second solver shares it)
    shared_nlp: InitVar[Nlp | None] = None

    def __post_init__(self, shared_nlp: Nlp | None) -> None:
        self.nlp = shared_nlp if shared_nlp is not None else build_nlp(self.spec, self.model)
        self.solver = make_solver(self.nlp, self.solver_name, self.max_iter)
        self.builds += 1
        # a ``*_jit`` solver falls back to the interpreted one without a working C compiler
        self.compiled = str(self.solver.name()).endswith("_jit")
        self._lbg, self._ubg = self._constraint_bounds()
        # index arrays of the stage-wise layout, so packing/unpacking is one numpy copy
        T, stride = self.spec.horizon, NZ + NW
        base = np.arange(T + 1)[:, None] * stride
        self._i_state = base + np.arange(NX)  # (T+1, 3)
        self._i_prev = base + NX + np.arange(NU)  # (T+1, 2)
        self._i_input = base[:T] + NZ + np.arange(NU)  # (T, 2)
        self._i_slack = base[:T, 0] + NZ + NU  # (T,)
        lim = self.limits
        self._lbx = np.full(self.spec.n_vars, -np.inf)
        self._ubx = np.full(self.spec.n_vars, np.inf)
        self._lbx[self._i_input] = [0.0, -lim.steer_max_rad]
        self._ubx[self._i_input] = [lim.speed_max_mps, lim.steer_max_rad]
        self._lbx[self._i_slack] = 0.0
        self._bounds: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()

    def _constraint_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lim, T = self.limits, self.spec.horizon
        lbg = np.zeros(self.nlp.n_g)
        ubg = np.zeros(self.nlp.n_g)
        for k, r in enumerate(self.nlp.rate_rows):
            dt = lim.tick_dt_s if k == 0 else self.spec.dt_s
            lbg[r : r + 2] = [-lim.decel_mps2 * dt, -lim.steer_rate_radps * dt]
            ubg[r : r + 2] = [lim.accel_mps2 * dt, lim.steer_rate_radps * dt]
        for r in self.nlp.road_rows:
            lbg[r : r + 2] = -np.inf
        for r in self.nlp.obstacle_rows:
            ubg[r : r + self.spec.n_obstacles] = np.inf
        assert len(self.nlp.rate_rows) == T
        return lbg, ubg

    def var_bounds(self, theta: Theta) -> tuple[np.ndarray, np.ndarray]:
        """(lbx, ubx): input bounds and ``0 <= eps <= d_min`` (cached per d_min; read-only)."""
        d_min = max(float(theta.d_min_m), 0.0)
        got = self._bounds.get(d_min)
        if got is None:
            ubx = self._ubx.copy()
            ubx[self._i_slack] = d_min
            lbx = self._lbx.copy()
            lbx.flags.writeable = ubx.flags.writeable = False
            got = self._bounds[d_min] = (lbx, ubx)
        return got

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return w[self._i_state], w[self._i_input], w[self._i_slack]

    def pack_guess(self, states: np.ndarray, inputs: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """A decision vector from a state/input trajectory (slack zero)."""
        w = np.empty(self.spec.n_vars)
        w[self._i_state] = states
        w[self._i_prev[0]] = u_prev
        w[self._i_prev[1:]] = inputs
        w[self._i_input] = inputs
        w[self._i_slack] = 0.0
        return w

    def solve(self, params: np.ndarray, guess: np.ndarray, theta: Theta) -> OcpSolution:
        """Solve once; never raises (a CasADi error becomes a failed solution)."""
        lbx, ubx = self.var_bounds(theta)
        if not (np.all(np.isfinite(params)) and np.all(np.isfinite(guess))):
            # never hand NaN/inf to a solver (FATROP may not terminate on them)
            states, inputs, slack = self.unpack(np.nan_to_num(guess))
            return OcpSolution(False, "non_finite_input", states, inputs, slack, guess, 0.0)
        guess = np.clip(guess, lbx, ubx)
        g = None
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            w, g, stats = self._call(guess, params, lbx, ubx)
            ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", 0) or 0)
        except Exception as exc:  # CasADi raises RuntimeError on evaluation errors
            w, ok, status, iters = guess.copy(), False, f"error: {exc}"[:200], 0
        solve_ms = (time.perf_counter() - t0) * 1e3
        cpu_ms = (time.thread_time() - c0) * 1e3
        if ok:
            ok = self._feasible(w, params, theta, g=g)
            if not ok:
                status = "infeasible_solution"
        states, inputs, slack = self.unpack(w)
        return OcpSolution(ok, status, states, inputs, slack, w, solve_ms, iters, cpu_ms)

    def _call(
        self, guess: np.ndarray, params: np.ndarray, lbx: np.ndarray, ubx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """One solver call through CasADi's buffer API: the numbers are copied into
        preallocated arrays bound once, instead of converting six arrays to ``DM`` and back
        (that conversion alone costs ~0.3 ms per call)."""
        io = getattr(self, "_io", None)
        if io is None:
            io = self._io = self._bind_buffer()
        if io is False:  # no buffer API in this CasADi: the plain call
            res = self.solver(x0=guess, p=params, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
            stats = self.solver.stats()
            return res["x"].full().reshape(-1), res["g"].full().reshape(-1), stats
        ins, outs, run = io
        with self._lock:  # one set of bound arrays: one solve at a time
            np.copyto(ins[0], guess)
            np.copyto(ins[1], params)
            np.copyto(ins[2], lbx)
            np.copyto(ins[3], ubx)
            run()
            return outs[0].copy(), outs[2].copy(), self._buf.stats()

    def _bind_buffer(self) -> Any:
        solver = self.solver
        if not hasattr(solver, "buffer"):
            return False
        buf, run = solver.buffer()
        n_in = [solver.nnz_in(i) for i in range(solver.n_in())]
        ins = [np.zeros(n) for n in n_in]  # x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0
        assert solver.name_in()[:6] == ["x0", "p", "lbx", "ubx", "lbg", "ubg"]
        ins[4][:] = self._lbg
        ins[5][:] = self._ubg
        outs = [np.zeros(solver.nnz_out(i)) for i in range(solver.n_out())]
        assert solver.name_out()[:3] == ["x", "f", "g"]
        for i, a in enumerate(ins):
            buf.set_arg(i, memoryview(a))
        for i, a in enumerate(outs):
            buf.set_res(i, memoryview(a))
        self._buf = buf  # keeps the binding alive
        return ins, outs, run

    def _feasible(
        self,
        w: np.ndarray,
        params: np.ndarray,
        theta: Theta,
        tol: float = 1e-3,
        g: np.ndarray | None = None,
    ) -> bool:
        """Check the returned point against the constraints (solvers may stop early).

        ``g`` is the solver's own constraint values at ``w`` when it returned them.
        """
        if g is None or g.shape != self._lbg.shape:
            g = self._g_fn(w, params)
        lo, hi = self._lbg - tol, self._ubg + tol
        return bool(np.all(g >= lo) and np.all(g <= hi))

    @property
    def _g_fn(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        fn = getattr(self, "_g_cached", None)
        if fn is None:
            import casadi as ca

            cf = ca.Function(
                "g", [self.nlp.problem["x"], self.nlp.problem["p"]], [self.nlp.problem["g"]]
            )

            def fn(w: np.ndarray, p: np.ndarray) -> np.ndarray:
                return np.asarray(cf(w, p)).reshape(-1)

            self._g_cached = fn
        return fn


def dummy_obstacle(x_m: float, y_m: float) -> np.ndarray:
    """A padding obstacle far from the ego: keeps the problem shape fixed."""
    return np.array([x_m + FAR_M, y_m + FAR_M, 1.0, 0.0, 1.0, 1.0])


__all__ = [
    "FAR_M",
    "JIT_CACHE_ENV",
    "SOLVERS",
    "Limits",
    "Nlp",
    "OcpSolution",
    "OcpSolver",
    "OcpSpec",
    "SolverFactory",
    "StageData",
    "Theta",
    "UnknownSolverError",
    "build_nlp",
    "dummy_obstacle",
    "fatrop_jit_solver",
    "fatrop_solver",
    "ipopt_jit_solver",
    "ipopt_solver",
    "jit_cache_dir",
    "make_solver",
    "pack_params",
    "register_solver",
]
