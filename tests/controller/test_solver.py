"""The solver is built once: switching strategies (theta, path) only changes parameters."""

from __future__ import annotations

import casadi
import pytest

from services.controller.config import ConfigError, load_config
from services.controller.ocp import OcpSolver
from services.controller.smpc import SemanticMPC
from services.controller.solvers import SOLVERS, UnknownSolverError
from shared.messages import ObjectList, Strategy
from tests.controller.canned import ego_at, obj, straight_route


def test_strategy_switch_does_not_rebuild_the_solver(mpc: SemanticMPC, monkeypatch):
    calls = []
    real = casadi.nlpsol
    monkeypatch.setattr(casadi, "nlpsol", lambda *a, **k: calls.append(a) or real(*a, **k))
    solver_before = mpc.ocp.solver
    route = straight_route()
    objs = ObjectList(sim_time_s=0.0, tick=0, objects=[obj(1, 20.0, 0.0, vx_mps=1.0)])
    thetas = []
    mpc.reset()
    for k, s in enumerate([None, *Strategy, None]):
        ego = ego_at(speed_mps=3.0, t_s=0.05 * k, tick=k)
        cmd = mpc.make_step(ego, objs, route, s)
        assert cmd.solver_status == "ok"
        thetas.append(mpc.last_theta)
    assert calls == []
    assert mpc.ocp.solver is solver_before
    assert mpc.builds == 1
    assert len({t for t in thetas}) >= 5  # the templates really differ


@pytest.mark.parametrize("name", sorted(n for n in SOLVERS if not n.endswith("_jit")))
def test_registered_solvers_agree_on_a_simple_problem(name: str):
    """Every non-jit solver of the registry solves the same step to the same first input."""
    ref = SemanticMPC()
    other = SemanticMPC(solver=name)
    ref.time_budget_ms = other.time_budget_ms = None  # independent of the machine's load
    ego = ego_at(speed_mps=3.0)
    objs = ObjectList(sim_time_s=0.0, tick=0, objects=[obj(1, 12.0, 0.5, vx_mps=1.0)])
    a = ref.make_step(ego, objs, straight_route(), None)
    b = other.make_step(ego, objs, straight_route(), None)
    assert a.solver_status == b.solver_status == "ok"
    assert b.speed_mps == pytest.approx(a.speed_mps, abs=0.02)
    assert b.steer_rad == pytest.approx(a.steer_rad, abs=0.02)


def test_unknown_solver_lists_the_known_ones():
    with pytest.raises(UnknownSolverError, match=r"fatrop.*ipopt"):
        OcpSolver(solver_name="nope")


@pytest.mark.parametrize(
    ("old", "new", "says"),
    [
        ("d_min_m = 0.8", "d_minn_m = 0.8", r"follow.*d_minn_m"),  # a typo names the field
        # ``inf`` is a valid TOML float; as a weight it makes every solve fail (non-finite)
        ("w_s = 1.0", "w_s = inf", r"w_s.*finite"),
    ],
)
def test_a_bad_config_value_names_the_file_and_the_field(tmp_path, old, new, says):
    text = load_config.__globals__["DEFAULT_TEMPLATES"].read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError, match=rf"(?s)bad\.toml.*{says}"):
        load_config(bad)


def test_a_config_that_is_not_utf8_is_named(tmp_path):
    text = load_config.__globals__["DEFAULT_TEMPLATES"].read_text()
    raw = tmp_path / "latin.toml"
    raw.write_bytes(text.encode() + b"# caf\xe9\n")
    with pytest.raises(ConfigError, match=r"latin\.toml.*UTF-8"):
        load_config(raw)


def test_config_missing_template(tmp_path):
    text = load_config.__globals__["DEFAULT_TEMPLATES"].read_text()
    cut = text[: text.index("[strategies.stop]")]
    path = tmp_path / "cut.toml"
    path.write_text(cut)
    with pytest.raises(ConfigError, match="stop"):
        load_config(path)
