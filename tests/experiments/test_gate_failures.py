"""A gate that gives no answer is not a quiet method: ``eamp run`` with the openai gate.

A model's answer that is not in the format is the model's doing (raw 0, warned about, the
episode stands); a gate that cannot be reached is the service's (the episode is no result of
the method, exit status 1). Both against real HTTP: the OpenAI stand-in, and a closed port.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eamp.experiments.trace import load_trace
from tests.conftest import free_port
from tests.experiments.test_run_cli import eamp_run

pytestmark = pytest.mark.timeout(300)
ARGS = ["--scenario", "highway-brake", "--method", "eamp", "--seed", "1", "--time-limit-s", "3"]


def _openai_gate(model_env: dict[str, str], base_url: str) -> dict[str, str]:
    return {
        **model_env,
        "EAMP_TRIGGER_BACKEND": "openai",
        "EAMP_TRIGGER_OPENAI_BASE_URL": base_url,
        "EAMP_TRIGGER_OPENAI_TIMEOUT_S": "2",
    }


@pytest.mark.slow
def test_a_gate_that_cannot_be_reached_fails_the_run(model_env, tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = _openai_gate(model_env, f"http://127.0.0.1:{free_port()}/v1")
    p = eamp_run([*ARGS, "--json", "--no-plots", "--out", str(out)], env)
    assert p.returncode == 1, p.stderr[-3000:]
    res = json.loads(p.stdout)  # the metrics are still printed
    events = load_trace(Path(res["trace"])).triggers
    assert events and all(e["gate_error"] == "connection_error" for e in events)
    assert res["gate_errors"] == {"connection_error": len(events)}
    assert res["lockstep_gap_kinds"]["trigger:gate-error"] == len(events)
    assert f"trigger:gate-error on {len(events)} tick(s) (the gate gave no answer" in p.stderr
    log = (out / "logs" / "trigger.log").read_text()
    assert "connection_error" in log and '"gate_failures"' in log


@pytest.mark.slow
def test_an_answer_not_in_the_format_is_the_models_and_the_run_stands(
    model_env, openai_standin, tmp_path: Path
) -> None:
    out = tmp_path / "run"  # the stand-in answers "ok" to everything: no bit in it
    p = eamp_run(
        [*ARGS, "--json", "--no-plots", "--out", str(out)],
        _openai_gate(model_env, openai_standin.base_url),
    )
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)
    events = load_trace(Path(res["trace"])).triggers
    assert len(openai_standin.requests) == len(events) > 0
    assert res["gate_errors"] == {"unparseable": len(events)}
    assert "trigger:gate-error" not in res["lockstep_gap_kinds"]
    assert f"not in the format on {len(events)} evaluation(s)" in p.stderr
    assert not any(e["raw"] for e in events)
