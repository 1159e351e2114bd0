"""A method of one's own: a policy and a method registered by a plug-in (EAMP_PLUGINS), run
by ``eamp run`` like the paper's four. The plug-in is the shipped example
(``eamp.experiments.example_policy``: a TTC trigger)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import eamp.experiments.methods as methods
import services.trigger.policies as policies
from eamp.experiments.methods import Method, UnknownMethodError, get_method, register_method
from eamp.experiments.trace import load_trace
from services.trigger.clip import Clip
from services.trigger.policies import (
    BadPolicyError,
    NonePolicy,
    UnknownPolicyError,
    build_policy,
    known_policies,
    register_policy,
)
from services.trigger.settings import TriggerSettings
from shared.messages import EgoState, ObjectList, TrackedObject
from tests.experiments.test_run_cli import eamp_run

PLUGIN = {"EAMP_PLUGINS": "eamp.experiments.example_policy"}


EXAMPLE = "eamp.experiments.example_policy"


@pytest.fixture
def registries(monkeypatch):
    """What a test registers is gone after it, and the example plug-in's import too (its
    registrations went into the copies)."""
    monkeypatch.setattr(policies, "POLICIES", dict(policies.POLICIES))
    monkeypatch.setattr(methods, "METHODS", dict(methods.METHODS))
    had = EXAMPLE in sys.modules
    yield
    if not had:
        sys.modules.pop(EXAMPLE, None)


class Quiet(NonePolicy):
    name = "quiet"


def test_a_registered_policy_is_built_by_name(registries) -> None:
    def factory(settings):
        return Quiet()

    assert "quiet" not in known_policies()
    register_policy("quiet", factory)
    register_policy("quiet", factory)  # the same again: a no-op
    assert known_policies()[-1] == "quiet"
    assert build_policy(TriggerSettings(policy="quiet")).name == "quiet"
    with pytest.raises(ValueError, match="already registered"):
        register_policy("quiet", lambda s: Quiet())
    with pytest.raises(ValueError, match="built in"):
        register_policy("pcset", factory)
    with pytest.raises(ValueError, match="lowercase letters"):
        register_policy("My Policy", factory)  # could not travel in a TriggerEvent
    register_policy("other", factory)  # builds a policy by another name: refused when built
    with pytest.raises(BadPolicyError, match=r"'other'.*built a Quiet named 'quiet'"):
        build_policy(TriggerSettings(policy="other"))
    with pytest.raises(UnknownPolicyError, match=r"known: .*quiet.*EAMP_PLUGINS"):
        build_policy(TriggerSettings(policy="nope"))


def test_a_registered_method_needs_its_policy(registries) -> None:
    mine = Method(name="mine", label="Mine", trigger_policy="quiet")
    assert register_method(mine) is mine and register_method(mine) is mine
    with pytest.raises(UnknownMethodError, match=r"policy 'quiet', which is not registered"):
        get_method("mine", {})
    register_policy("quiet", lambda s: Quiet())
    assert get_method("mine", {}) == mine
    with pytest.raises(ValueError, match="built in"):
        register_method(Method(name="eamp", label="X", trigger_policy="quiet"))
    with pytest.raises(ValueError, match="registered otherwise"):
        register_method(Method(name="mine", label="Other", trigger_policy="quiet"))
    with pytest.raises(UnknownMethodError, match=r"unknown method 'ttc'.*EAMP_PLUGINS"):
        get_method("ttc", {})


def _clip(obj_x: float, obj_vx: float) -> Clip:
    ego = EgoState(sim_time_s=1.0, tick=20, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=4.0)
    car = TrackedObject(
        id=7, cls="car", x_m=obj_x, y_m=0.0, yaw_rad=0.0, vx_mps=obj_vx, vy_mps=0.0,
        length_m=4.0, width_m=1.8, confidence=0.9,
    )  # fmt: skip
    objs = ObjectList(sim_time_s=1.0, tick=20, objects=[car])
    return Clip(20, 1.0, (), (objs,), (ego,))


async def test_the_example_ttc_policy_fires_below_its_threshold(registries, monkeypatch) -> None:
    monkeypatch.delitem(sys.modules, EXAMPLE, raising=False)
    assert get_method("ttc", PLUGIN).trigger_policy == "ttc"  # the plug-in registered both
    from eamp.experiments.example_policy import TTCPolicy

    policy = TTCPolicy(threshold_s=3.0)
    # a stopped car 10 m ahead: the gap of 10 - 0.8 - 2 m closes at 4 m/s in 1.8 s
    d = await policy.evaluate(_clip(10.0, 0.0))
    assert d.raw and d.filtered and d.description == "time to collision 1.8 s with car id=7"
    assert not (await policy.evaluate(_clip(20.0, 0.0))).raw  # 4.3 s: above the threshold
    assert not (await policy.evaluate(_clip(10.0, 5.0))).raw  # it drives away
    assert not (await policy.evaluate(_clip(-10.0, 0.0))).raw  # behind the robot
    assert not (await policy.evaluate(Clip(0, 0.0, ()))).raw  # nothing seen yet


@pytest.mark.slow
def test_eamp_run_runs_a_plugin_method(model_env, tmp_path: Path) -> None:
    # highway-brake seed 1: the lead's brake brings the TTC below 3 s at 11.55 s
    args = ["--scenario", "highway-brake", "--method", "ttc", "--seed", "1"]
    args += ["--time-limit-s", "14", "--json", "--no-plots", "--out", str(tmp_path / "run")]
    p = eamp_run(args, {**model_env, **PLUGIN})
    assert p.returncode == 0, p.stderr[-3000:]
    assert "TTC: plug-in modules eamp.experiments.example_policy" in p.stderr
    out = json.loads(p.stdout)
    assert out["method"] == "ttc" and out["triggers"] >= 1 and out["strategies"]
    trace = load_trace(Path(out["trace"]))
    assert {e["policy"] for e in trace.triggers} == {"ttc"}
    assert any(e["description"].startswith("time to collision") for e in trace.triggers)
    assert trace.decisions, "the student answered the plug-in's trigger"


def test_eamp_run_names_a_plugin_that_does_not_import(tmp_path: Path) -> None:
    args = ["--scenario", "highway-brake", "--method", "ttc", "--out", str(tmp_path / "r")]
    p = eamp_run(args, {"EAMP_PLUGINS": "eamp_no_such_module"})
    assert p.returncode == 2
    assert "error: EAMP_PLUGINS: module 'eamp_no_such_module' did not import" in p.stderr
    assert not (tmp_path / "r").exists()  # refused before anything started


BUGGY = """
from eamp.experiments.methods import Method, register_method
from services.trigger.policies import Decision, Policy, register_policy


class Buggy(Policy):
    name = "buggy"

    async def evaluate(self, clip):
        if clip.sim_time_s >= 1.0:
            raise KeyError("speed")
        return Decision(True, True, "on from the start")


register_policy("buggy", lambda settings: Buggy())
register_method(Method(name="buggy", label="Buggy", trigger_policy="buggy"))
"""


@pytest.fixture
def buggy_env(tmp_path: Path, model_env) -> dict[str, str]:
    (tmp_path / "eamp_test_buggy.py").write_text(BUGGY, encoding="utf-8")
    path = os.pathsep.join(p for p in (str(tmp_path), os.environ.get("PYTHONPATH", "")) if p)
    return {**model_env, "EAMP_PLUGINS": "eamp_test_buggy", "PYTHONPATH": path}


@pytest.mark.slow
def test_a_policy_that_raises_fails_the_run_and_says_where(buggy_env, tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["--scenario", "highway-brake", "--method", "buggy", "--seed", "1"]
    args += ["--time-limit-s", "3", "--json", "--no-plots", "--out", str(out)]
    p = eamp_run(args, buggy_env)
    assert p.returncode == 1, p.stderr[-3000:]
    res = json.loads(p.stdout)  # the metrics are still printed, for debugging
    kinds = res["lockstep_gap_kinds"]  # (a wait that ran out on a busy machine may add one)
    assert {k for k in kinds if k.endswith("error")} == {"trigger:policy-error"}
    n = kinds["trigger:policy-error"]
    assert 0 < n <= res["lockstep_gaps"] and res["policy_errors"] > 0
    where = f"trigger:policy-error on {n} tick(s) (traceback in {out}/logs/trigger.log)"
    assert where in p.stderr
    assert "KeyError: 'speed'" in (out / "logs" / "trigger.log").read_text()
    trace = load_trace(Path(res["trace"]))
    assert trace.triggers[0]["filtered"] and not trace.triggers[-1]["filtered"]  # not held on
    assert trace.triggers[-1]["description"] == "policy error: KeyError: 'speed'"


@pytest.mark.slow
def test_the_bench_keeps_no_episode_whose_policy_raised(buggy_env, tmp_path: Path) -> None:
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "eamp", "bench", "exp3", "--methods", "buggy", "--trials", "1"]
    cmd += ["--workers", "1", "--no-progress", "--json", "--out", str(out)]
    env = {**os.environ, **buggy_env}
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 1, p.stderr[-3000:]
    report = json.loads(p.stdout)
    assert report["episodes_missing"] == 1 and len(report["errors"]) == 1
    assert "a service's tick failed: trigger:policy-error on" in json.dumps(report["errors"])
    assert not list((out / "episodes").glob("*.json"))  # a fixed policy runs it again


@pytest.mark.slow
def test_a_policy_that_raises_fails_a_realtime_run_too(buggy_env, tmp_path: Path) -> None:
    # realtime has no lockstep acks and so no gaps: the trace's events are what say it
    out = tmp_path / "run"
    args = ["--scenario", "highway-brake", "--method", "buggy", "--seed", "1", "--mode"]
    args += ["realtime", "--time-limit-s", "3", "--json", "--no-plots", "--out", str(out)]
    p = eamp_run(args, buggy_env)
    assert p.returncode == 1, p.stderr[-3000:]
    res = json.loads(p.stdout)
    assert res["mode"] == "realtime" and res["lockstep_gaps"] == 0
    n = res["policy_errors"]
    trace = load_trace(Path(res["trace"]))
    said = [e for e in trace.triggers if e["description"].startswith("policy error: KeyError")]
    assert n == len(said) > 0
    assert f"trigger:policy-error on {n} tick(s) (traceback in {out}/logs/trigger.log)" in p.stderr


DYING = """
import os

from eamp.experiments.methods import Method, register_method
from services.trigger.policies import Decision, Policy, register_policy


class Dying(Policy):
    name = "dying"

    async def evaluate(self, clip):
        if clip.sim_time_s >= 2.0:
            os._exit(9)  # the trigger process dies, as if killed
        return Decision(True, True, "on from the start")


register_policy("dying", lambda settings: Dying())
register_method(Method(name="dying", label="Dying", trigger_policy="dying"))
"""


@pytest.mark.slow
def test_a_trigger_that_dies_is_reported_and_the_lockstep_episode_goes_on(
    model_env, tmp_path: Path
) -> None:
    """The strategy acks after the trigger's ack, so with the trigger gone it never acks:
    the controller waits for neither (not 30 s per tick), keeps the last strategy, and the
    run names the dead service and exits 1, with the metrics kept."""
    (tmp_path / "eamp_test_dying.py").write_text(DYING, encoding="utf-8")
    path = os.pathsep.join(p for p in (str(tmp_path), os.environ.get("PYTHONPATH", "")) if p)
    env = {**model_env, "EAMP_PLUGINS": "eamp_test_dying", "PYTHONPATH": path}
    out = tmp_path / "run"
    args = ["--scenario", "highway-brake", "--method", "dying", "--seed", "1"]
    args += ["--time-limit-s", "8", "--json", "--no-plots", "--out", str(out)]
    p = eamp_run(args, env)
    assert p.returncode == 1, p.stderr[-3000:]
    res = json.loads(p.stdout)
    assert set(res["services_died"]) == {"trigger"}
    assert res["services_died"]["trigger"].startswith("exited with code 9")
    assert "error: the trigger service exited with code 9" in p.stderr
    assert res["ticks"] >= 150  # the episode ran to its time limit (8 s of 0.05 s ticks)
    log = (out / "logs" / "controller.log").read_text()
    assert "upstream gone" in log and "acks after a gone upstream" in log
    trace = load_trace(Path(res["trace"]))
    held = {t["strategy"] for t in trace.ticks if t["t_s"] > 4.0}
    assert len(held) == 1 and None not in held  # the last strategy, held to the end


MINE = """
from eamp.experiments.methods import Method, register_method

register_method(Method(name="mine", label="Mine", trigger_policy="periodic"))
"""
SHADOW = "raise RuntimeError('the user\\'s own module was imported instead of the package')\n"


@pytest.mark.slow
def test_a_plugin_beside_the_user_is_found_and_their_own_shared_py_shadows_nothing(
    model_env, tmp_path: Path
) -> None:
    # the installed console script, run where a researcher keeps a plug-in next to files
    # named like the package's top-level modules: the plug-in is found (the script's
    # sys.path has no working directory) and the services' imports are the package's
    (tmp_path / "eamp_mine.py").write_text(MINE, encoding="utf-8")
    (tmp_path / "shared.py").write_text(SHADOW, encoding="utf-8")
    (tmp_path / "services").mkdir()
    (tmp_path / "services" / "__init__.py").write_text(SHADOW, encoding="utf-8")
    script = Path(sys.executable).with_name("eamp")
    out = tmp_path / "run"
    cmd = [str(script), "run", "--scenario", "highway-brake", "--method", "mine", "--seed", "1"]
    cmd += ["--time-limit-s", "2", "--json", "--no-plots", "--out", str(out)]
    env = {**os.environ, **model_env, "EAMP_PLUGINS": "eamp_mine"}
    p = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)
    assert res["method"] == "mine" and res["lockstep_gaps"] == 0
