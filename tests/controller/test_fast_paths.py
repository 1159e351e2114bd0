"""The per-tick fast paths: vectorised geometry and packing, the jit object cache, fallbacks.

None of these tests compiles the NLP (that takes 10-60 s): the cache is exercised on a tiny C
file, and the compiled solver's fallback without a C compiler is checked directly.
"""

from __future__ import annotations

import math
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.controller.ocp import Limits, OcpSolver, OcpSpec, Theta
from services.controller.route import RouteGeometry
from services.controller.smpc import SemanticMPC
from shared.messages import ObjectList, Route, RoutePoint
from tests.controller.canned import ego_at, obj, straight_route

JIT_CC = Path(__file__).resolve().parents[2] / "services" / "controller" / "jit_cc.py"


def curved_route() -> Route:
    pts = [
        RoutePoint(
            x_m=20.0 * math.sin(a),
            y_m=20.0 * (1.0 - math.cos(a)),
            left_bound_m=5.0,
            right_bound_m=2.0,
            speed_limit_mps=6.0,
        )
        for a in np.linspace(0.0, 2.5, 40)
    ]
    return Route(sim_time_s=0.0, route_id="arc", lane_width_m=3.5, points=pts)


def test_projection_matches_a_dense_brute_force_search():
    geom = RouteGeometry(curved_route())
    rng = np.random.default_rng(3)
    xy = rng.uniform([-5.0, -5.0], [25.0, 30.0], size=(25, 2))
    s, lat = geom.project_many(xy)
    dense = np.linspace(0.0, geom.length_m, 20001)
    centre = geom.centre(dense)
    for p, s_i, lat_i in zip(xy, s, lat, strict=True):
        d = np.linalg.norm(centre - p, axis=1)
        j = int(np.argmin(d))
        if 0 < j < len(dense) - 1:  # inside the route: the foot point is the nearest point
            # the foot point is at least as near as any dense sample, and at that sample
            foot = geom.centre(np.array([s_i]))[0]
            assert np.linalg.norm(foot - p) <= d[j] + 1e-9
            assert s_i == pytest.approx(dense[j], abs=0.05)
            # at a corner the foot is the vertex and the lateral is measured across the
            # segment's tangent, so it is at most the distance
            assert abs(lat_i) <= d[j] + 1e-3
        # the one-point API is the same computation
        assert geom.project(float(p[0]), float(p[1])) == (pytest.approx(s_i), pytest.approx(lat_i))


def test_guess_packing_round_trips_and_bounds_follow_d_min():
    ocp = OcpSolver(OcpSpec(), Limits(), "fatrop", 50)
    T = ocp.spec.horizon
    rng = np.random.default_rng(0)
    states, inputs = rng.normal(size=(T + 1, 3)), rng.normal(size=(T, 2))
    u_prev = np.array([1.5, -0.1])
    w = ocp.pack_guess(states, inputs, u_prev)
    s2, i2, eps = ocp.unpack(w)
    assert np.array_equal(s2, states) and np.array_equal(i2, inputs) and not eps.any()
    lbx, ubx = ocp.var_bounds(Theta(1.0, 1.0, 10.0, 0.7, 1.0))
    _, ub_in, ub_eps = ocp.unpack(ubx)
    _, lb_in, lb_eps = ocp.unpack(lbx)
    assert np.all(ub_eps == 0.7) and np.all(lb_eps == 0.0)
    assert np.all(ub_in == [ocp.limits.speed_max_mps, ocp.limits.steer_max_rad])
    assert np.all(lb_in == [0.0, -ocp.limits.steer_max_rad])
    _, _, ub_eps2 = ocp.unpack(ocp.var_bounds(Theta(1.0, 1.0, 10.0, 1.2, 1.0))[1])
    assert np.all(ub_eps2 == 1.2)
    assert np.all(np.isinf(lbx[ocp._i_state])) and np.all(np.isinf(ubx[ocp._i_prev]))


def test_solver_constraint_values_agree_with_an_independent_evaluation(mpc: SemanticMPC):
    """The feasibility check uses the solver's own g; it equals g evaluated afresh."""
    mpc.reset()
    objs = ObjectList(sim_time_s=0.0, tick=0, objects=[obj(1, 15.0, 0.3, vx_mps=1.0)])
    ego = ego_at(speed_mps=4.0)
    params, guess, theta, _ref = mpc.prepare(ego, objs, straight_route(), None)
    lbx, ubx = mpc.ocp.var_bounds(theta)
    w, g, stats = mpc.ocp._call(np.clip(guess, lbx, ubx), params, lbx, ubx)
    assert stats["success"]
    assert np.allclose(g, mpc.ocp._g_fn(w, params), rtol=0.0, atol=1e-12)


def wrapper(cache: Path, cc: str) -> list[str]:
    return [sys.executable, str(JIT_CC), "--cache", str(cache), "--cc", cc]


def _counting_cc(tmp_path: Path, real_cc: str) -> tuple[str, Path]:
    log = tmp_path / "cc-calls.log"
    script = tmp_path / "cc.sh"
    # counts compilations (not the ``--version`` queries of the cache key)
    script.write_text(
        f'#!/bin/sh\n[ "$1" = --version ] || echo x >> "{log}"\nexec "{real_cc}" "$@"\n'
    )
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return str(script), log


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_jit_cache_compiles_a_source_once_whatever_its_temporary_name(tmp_path: Path):
    cc, log = _counting_cc(tmp_path, shutil.which("gcc") or "gcc")
    cache = tmp_path / "cache"
    objs = []
    for name in ("smpc_jitAAAA", "smpc_jitBBBB"):  # CasADi's random per-process suffixes
        src = tmp_path / f"{name}.c"
        src.write_text(f"double {name}_twice(double x) {{ return 2.0 * x; }}\n")
        out = tmp_path / f"{name}.o"
        rc = subprocess.call([*wrapper(cache, cc), "-O1", "-fPIC", "-c", str(src), "-o", str(out)])
        assert rc == 0 and out.stat().st_size > 0
        assert not src.exists()  # the wrapper removes CasADi's leftover source
        objs.append(out.read_bytes())
    assert log.read_text().count("x") == 1  # the second build was a cache hit
    assert objs[0] == objs[1]
    assert len(list(cache.glob("*.o"))) == 1


def test_jit_cache_reports_a_compile_error(tmp_path: Path):
    if not shutil.which("gcc"):
        pytest.skip("no gcc: a missing compiler is the fallback test's case")
    src = tmp_path / "smpc_jitBAD.c"
    src.write_text("this is not C\n")
    rc = subprocess.call(
        [*wrapper(tmp_path / "c", "gcc"), "-c", str(src), "-o", str(tmp_path / "x.o")],
        stderr=subprocess.DEVNULL,
    )
    assert rc != 0 and not list((tmp_path / "c").glob("*.o"))


def test_compiled_solver_falls_back_without_a_compiler(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("EAMP_CONTROLLER_JIT_CACHE_DIR", str(tmp_path / "cache"))
    mpc = SemanticMPC(solver="fatrop_jit")
    assert mpc.ocp.compiled is False and mpc.builds == 1
    objs = ObjectList(sim_time_s=0.0, tick=0, objects=[obj(1, 20.0, 0.0)])
    cmd = mpc.make_step(ego_at(speed_mps=3.0), objs, straight_route(), None)
    assert cmd.solver_status == "ok" and cmd.fallback is None
    assert os.environ["CC"].endswith("no-such-cc")


def test_scalar_speed_limit_equals_the_interpolation():
    varying = curved_route().model_copy(
        update={
            "points": [
                p.model_copy(update={"speed_limit_mps": 3.0 + 0.1 * i})
                for i, p in enumerate(curved_route().points)
            ]
        }
    )
    for route in (curved_route(), varying):
        geom = RouteGeometry(route)
        for s_m in (-3.0, 0.0, 7.3, 0.5 * geom.length_m, geom.length_m + 4.0):
            assert geom.speed_limit_at(s_m) == float(geom.speed_limit_mps(s_m))


def test_jit_scratch_directories_of_dead_processes_are_swept(tmp_path: Path):
    from services.controller.jit import _build_dir

    root = tmp_path / "build"
    stale = root / "999999999-dead"  # no such pid
    stale.mkdir(parents=True)
    (stale / "tmp_casadi_compiler_shellX.so").write_bytes(b"\0" * 16)
    mine = _build_dir(root)
    assert not stale.exists()
    assert mine.is_dir() and mine.name.startswith(f"{os.getpid()}-")
    assert _build_dir(root).is_dir() and mine.is_dir()  # a live process's directory stays


def test_compiled_and_interpreted_solvers_give_the_same_plans(mpc: SemanticMPC):
    """Lockstep results must not depend on whether a machine has gcc: the default compiled
    solver and its interpreted fallback do the same arithmetic, bit for bit."""
    from shared.messages import ObjectClass, Strategy
    from tests.controller.canned import rollout

    if not mpc.ocp.compiled:
        pytest.skip("no compiled solver on this machine: nothing to compare")
    plain = SemanticMPC(solver="fatrop")
    plain.time_budget_ms = None
    assert not plain.ocp.compiled
    scene = [
        obj(1, 14.0, 0.2, vx_mps=1.0),
        obj(2, 9.0, -3.0, vy_mps=0.9, cls=ObjectClass.PEDESTRIAN),
        obj(3, 22.0, 1.2, cls=ObjectClass.UNKNOWN, length_m=1.0, width_m=1.0),
    ]
    for strategy in (None, Strategy.NUDGE, Strategy.YIELD):
        a = rollout(mpc, ego_at(speed_mps=3.0), scene, straight_route(), strategy, 30)
        b = rollout(plain, ego_at(speed_mps=3.0), scene, straight_route(), strategy, 30)
        assert [(c.speed_mps, c.steer_rad) for c in a.commands] == [
            (c.speed_mps, c.steer_rad) for c in b.commands
        ]
