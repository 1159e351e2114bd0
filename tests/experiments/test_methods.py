"""The four methods are one stack with different trigger settings; missing models are named."""

from __future__ import annotations

import pytest

from eamp.experiments.methods import (
    METHODS,
    Method,
    MissingModelError,
    UnknownMethodError,
    backend_notes,
    check_latency_profile,
    check_models,
    get_method,
    service_env,
)


def test_methods_differ_only_in_the_trigger_policy() -> None:
    envs = {name: service_env(m, "paper") for name, m in METHODS.items()}
    policies = {name: e["trigger"]["EAMP_TRIGGER_POLICY"] for name, e in envs.items()}
    assert policies == {"rda": "none", "pcs": "periodic", "ocp": "confidence", "eamp": "pcset"}
    for svc in ("strategy", "controller"):
        assert len({tuple(sorted(e[svc].items())) for e in envs.values()}) == 1
    for e in envs.values():
        assert e["trigger"]["EAMP_TRIGGER_LATENCY"] == "paper"
        assert e["strategy"]["EAMP_STRATEGY_LATENCY_PROFILE"] == "paper"


def test_unknown_method_and_profile_list_the_known_ones() -> None:
    with pytest.raises(UnknownMethodError, match="rda, pcs, ocp, eamp"):
        get_method("mpc", {})
    with pytest.raises(ValueError, match="measured, paper"):
        service_env(get_method("rda", {}), "fast")


def test_fixed_latencies_go_to_the_services_that_use_them() -> None:
    spec = check_latency_profile(" Paper, trigger=100ms ,student=500")
    assert spec == "paper,trigger=100,student=500"  # one spelling: results resume by it
    env = service_env(get_method("eamp", {}), spec)
    assert env["trigger"]["EAMP_TRIGGER_LATENCY"] == "100.0"
    assert env["strategy"]["EAMP_STRATEGY_LATENCY_PROFILE"] == "paper"
    assert env["strategy"]["EAMP_STRATEGY_PAPER_LATENCY__STUDENT_MS"] == "500.0"
    assert "EAMP_STRATEGY_PAPER_LATENCY__TEACHER_MS" not in env["strategy"]  # not given
    measured = service_env(get_method("eamp", {}), "measured,trigger=0")
    assert measured["trigger"]["EAMP_TRIGGER_LATENCY"] == "0.0"
    assert measured["strategy"]["EAMP_STRATEGY_LATENCY_PROFILE"] == "measured"


@pytest.mark.parametrize(
    ("spec", "says"),
    [
        ("paper,gate=5", "bad part 'gate=5'"),
        ("paper,student", "bad part 'student'"),
        ("paper,student=fast", "student needs a number of ms"),
        ("paper,student=-1", "student must be >= 0 ms"),
        ("paper,student=nan", "student must be >= 0 ms"),
        ("paper,student=1,student=2", "student given twice"),
        ("measured,student=500", "needs the paper base"),
        ("fixed,trigger=5", "unknown latency profile"),
    ],
)
def test_a_bad_latency_profile_says_what_is_wrong(spec: str, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        check_latency_profile(spec)


def test_a_missing_model_is_named_with_how_to_fix_it(tmp_path) -> None:
    env = {
        "EAMP_TRIGGER_CHECKPOINT": str(tmp_path / "no-gate.pt"),
        "EAMP_STRATEGY_CHECKPOINT_PATH": str(tmp_path / "no-student.pt"),
    }
    check_models(get_method("rda", {}), env)  # RDA never asks a model
    with pytest.raises(MissingModelError) as exc:
        check_models(get_method("eamp", {}), env)
    msg = str(exc.value)
    assert "no-gate.pt" in msg and "no-student.pt" in msg and "eamp train gate" in msg
    with pytest.raises(MissingModelError, match=r"no-student\.pt") as exc:
        check_models(get_method("ocp", {}), env)
    assert "no-gate.pt" not in str(exc.value)


def test_the_camera_is_on_request_and_never_off_for_a_method_that_reads_frames() -> None:
    from eamp.experiments.stack import camera_mode

    for name in ("pcs", "ocp", "eamp"):
        m = get_method(name, {})
        assert camera_mode(m) == "query"
        assert camera_mode(m, "stream") == "stream" and camera_mode(m, " Query ") == "query"
        assert camera_mode(m, "off") == camera_mode(m, "false") == "query"
        assert camera_mode(m, "true") == "stream" and camera_mode(m, "streem") == "streem"
    rda = get_method("rda", {})
    assert camera_mode(rda) == "off" and camera_mode(rda, "stream") == "stream"
    assert camera_mode(rda, "true") == "stream" and camera_mode(rda, "false") == "off"


def test_the_environment_swaps_a_methods_models_but_not_its_policy() -> None:
    """``EAMP_STRATEGY_BACKEND=hf-lora eamp run ...`` measures that model (and says so); it
    was silently replaced by the compact student. A policy is what makes the method."""
    env = {"EAMP_STRATEGY_BACKEND": "hf-lora", "EAMP_TRIGGER_BACKEND": " openai "}
    m = get_method("eamp", env)
    assert (m.strategy_backend, m.trigger_backend) == ("hf-lora", "openai")
    assert not m.needs_student and not m.needs_gate  # no compact model file is asked for
    svc = service_env(m, "paper")
    assert svc["strategy"]["EAMP_STRATEGY_BACKEND"] == "hf-lora"
    assert svc["trigger"]["EAMP_TRIGGER_BACKEND"] == "openai"
    notes = backend_notes(m, {})
    assert len(notes) == 2 and "EAMP_STRATEGY_BACKEND=hf-lora" in notes[1]
    plain = get_method("eamp", {})
    assert plain == METHODS["eamp"] and backend_notes(plain, {}) == []
    tuned = backend_notes(plain, {"EAMP_CONTROLLER_TEMPLATES": "/t.toml", "EAMP_PLUGINS": "x"})
    assert tuned == [
        "EAMP: the controller's templates from /t.toml",
        "EAMP: plug-in modules x (EAMP_PLUGINS)",
    ]
    assert get_method("pcs", {"EAMP_TRIGGER_POLICY": "periodic"}) == METHODS["pcs"]
    with pytest.raises(UnknownMethodError, match=r"EAMP_TRIGGER_POLICY='none'.*'pcset'"):
        get_method("eamp", {"EAMP_TRIGGER_POLICY": "none"})


def test_a_plugin_method_that_asks_the_gate_says_so_and_its_gate_is_checked() -> None:
    plain = Method(name="mine", label="Mine", trigger_policy="periodic")
    gated = Method(name="mine", label="Mine", trigger_policy="periodic", uses_gate=True)
    assert not plain.needs_gate and gated.needs_gate
    other = gated.model_copy(update={"trigger_backend": "openai"})
    assert not other.needs_gate  # no compact gate file is read then
    env = {"EAMP_TRIGGER_CHECKPOINT": "/nonexistent/gate.pt"}
    with pytest.raises(MissingModelError, match=r"the compact PC-SET gate /nonexistent/gate\.pt"):
        check_models(gated, env)
    check_models(plain, env)  # a policy without the gate runs without its file
