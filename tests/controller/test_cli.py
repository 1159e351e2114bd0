"""Entry points: ``python -m services.controller --help`` and ``eamp bench mpc --json``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_service_help():
    out = subprocess.run(
        [sys.executable, "-m", "services.controller", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0
    assert "--solver" in out.stdout and "EAMP_CONTROLLER_" in out.stdout


def _build_solver(env: dict, cwd: Path, *options: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.controller", "--build-solver", *options],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


def test_build_solver_builds_the_configured_solver_and_exits(tmp_path):
    """The ``make setup`` step: the default (compiled, cached) solver is built, nothing else."""
    import os
    import shutil

    env = {**os.environ, "EAMP_CONTROLLER_JIT_CACHE_DIR": str(tmp_path / "jit")}
    out = _build_solver(env, ROOT, "--solver", "fatrop")
    assert out.returncode == 0, out.stderr
    assert "solver fatrop: built" in out.stdout and "compiled=false" in out.stdout
    assert "rescue" not in out.stdout  # none unless asked for
    assert not (tmp_path / "jit").exists()  # the interpreted solver compiles nothing
    if shutil.which("gcc"):
        from services.controller.config import load_config

        assert load_config().solver == "fatrop_jit"


def test_rescue_solver_option_turns_it_on_off_or_refuses_an_unknown_name(tmp_path):
    import os

    env = {**os.environ, "EAMP_CONTROLLER_JIT_CACHE_DIR": str(tmp_path / "jit")}
    on = _build_solver(env, ROOT, "--solver", "fatrop", "--rescue-solver", "ipopt")
    assert on.returncode == 0, on.stderr
    assert "solver fatrop: built" in on.stdout and "; rescue smpc_ipopt" in on.stdout
    off = {**env, "EAMP_CONTROLLER_RESCUE_SOLVER": "ipopt"}
    off = _build_solver(off, ROOT, "--solver", "fatrop", "--rescue-solver", "")
    assert off.returncode == 0, off.stderr
    assert "solver fatrop: built" in off.stdout and "rescue" not in off.stdout
    bad = _build_solver(env, ROOT, "--solver", "fatrop", "--rescue-solver", "nope")
    assert bad.returncode == 2
    assert "error: unknown MPC solver 'nope'" in bad.stderr and "Traceback" not in bad.stderr


def test_compiled_solver_is_built_outside_the_working_directory(tmp_path):
    """CasADi writes its C source into the cwd, and a container's cwd may be read-only (USER
    nobody): the build must run in the solver's scratch directory. A compiler wrapper records
    where it was called from."""
    import os
    import shutil

    import pytest

    cc = shutil.which(os.environ.get("CC", "gcc"))
    if not cc:
        pytest.skip("no C compiler: the interpreted fallback is tested elsewhere")
    log, wrapper, cwd = tmp_path / "cwd.log", tmp_path / "cc.sh", tmp_path / "cwd"
    wrapper.write_text(f'#!/bin/sh\npwd -P >> {log}\nexec {cc} "$@"\n')
    wrapper.chmod(0o755)
    cwd.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CC": str(wrapper)}
    out = _build_solver(env, cwd)
    assert out.returncode == 0, out.stderr
    assert "solver fatrop_jit: built" in out.stdout and "compiled=true" in out.stdout
    called_from = set(log.read_text().split())
    assert called_from and str(cwd.resolve()) not in called_from
    assert not list(cwd.iterdir())


def test_unknown_solver_is_a_clear_error(zenoh_env):
    out = subprocess.run(
        [sys.executable, "-m", "services.controller", "--solver", "nope"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env=zenoh_env,
    )
    assert out.returncode == 2
    assert "fatrop" in out.stderr and "nope" in out.stderr


def test_bench_mpc_json_is_one_object_with_the_figures():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "eamp",
            "bench",
            "mpc",
            "--json",
            "--solves",
            "12",
            "--solver",
            "fatrop",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    for key in ("p50_ms", "p95_ms", "max_ms", "solver", "baseline_p50_ms", "speedup"):
        assert key in data
    assert data["solver"] == "fatrop" and data["compiled"] is False
    # p50/p95 time the whole make_step, which contains the solver call
    assert data["solver_p50_ms"] <= data["p50_ms"] and "make_step" in data["timed"]
    assert data["solves"] == 12 and data["n_obstacles"] == 8 and data["solver_builds"] == 1
    assert data["p50_ms"] <= data["p95_ms"] <= data["max_ms"]
