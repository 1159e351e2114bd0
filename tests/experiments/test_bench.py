"""Experiment runner: aggregation and tables (pure), and resuming from stored results (real)."""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

import pytest

from eamp.experiments.bench import plan_exp2, plan_exp3, run_experiment
from eamp.experiments.results import load_result, pending, result_path, write_result
from eamp.experiments.tables import TTC_HORIZON_S, aggregate, markdown_table
from eamp.provenance import controller_fingerprint, user_settings
from services.world.metrics import METRICS_VERSION


def _rec(
    level: str, method: str, ok: bool, ttc: float | None, ftime: float, dep: int | None = 0
) -> dict:
    rec = {
        "task_group": level,
        "method": method,
        "state": "success" if ok else "collision",
        "success": ok,
        "collision": not ok,
        "timeout": False,
        "min_ttc": ttc,
        "ftime": ftime,
        "tlen": 100.0 + ftime,
        "svar": 1.0,
        "triggers": 2,
    }
    if dep is not None:  # None: a result stored before the metric existed
        rec["road_departures"] = dep
        rec["fallbacks"] = {"emergency_stop": dep} if dep else {}
    return rec


def test_aggregate_means_over_trials_and_successes() -> None:
    rows = aggregate(
        [
            _rec("hard", "eamp", True, 2.0, 30.0),
            _rec("hard", "eamp", True, None, 34.0),  # no conflict within the TTC horizon
            _rec("hard", "rda", True, 1.0, 31.0),
            _rec("hard", "rda", False, 0.0, 12.0, dep=2),  # a collision ends early: not in ftime
            _rec("easy", "rda", True, 1.5, 28.0, dep=None),
            _rec("easy", "rda", True, 1.5, 28.0, dep=1),  # a cell of old and new results
        ]
    )
    assert [(r["level"], r["method"]) for r in rows] == [
        ("easy", "rda"),
        ("hard", "rda"),
        ("hard", "eamp"),
    ]
    eamp = rows[2]
    assert eamp["srate"] == 1.0 and eamp["ttc"] == pytest.approx((2.0 + TTC_HORIZON_S) / 2)
    assert eamp["ftime"] == pytest.approx(32.0)
    rda = rows[1]
    assert rda["srate"] == 0.5 and rda["ttc"] == pytest.approx(0.5)
    assert rda["ftime"] == pytest.approx(31.0) and rda["collisions"] == 1
    assert rda["road_departures"] == 2 and eamp["road_departures"] == 0
    assert rows[0]["road_departures"] is None  # unknown (one result lacks it), not 1
    assert rda["fallbacks"] == {"emergency_stop": 2} and eamp["fallbacks"] == {}
    assert rows[0]["fallbacks"] is None
    md = markdown_table(rows)
    assert md.splitlines()[0].startswith("| Level | Method | SRate")
    assert md.splitlines()[0].endswith("| Off-road | n |")
    assert "| Hard | RDA | 50 | 0.50 |" in md and "| **1.00** | 2 | 2 |" in md
    assert "| Easy | RDA | 100 | 1.50 | 28.00 | 128.00 | 1.00 | - | 2 |" in md
    assert "|  | EAMP | **100** | **3.50** |" in md  # best of its level in bold
    md3 = markdown_table(aggregate([_rec("", "ocp", True, 1.0, 38.0)], by_level=False), False)
    assert "TTC" not in md3 and "| OCP | 100 | 38.00 |" in md3


def test_the_report_names_the_episodes_that_were_not_exact_lockstep(tmp_path, capsys) -> None:
    import dataclasses

    from eamp.experiments.bench import _print

    tasks = [
        dataclasses.replace(t, trace=False) for t in plan_exp2(3, methods=["rda"], levels=["easy"])
    ]
    for t, gaps in zip(tasks, (0, 4, 0), strict=True):
        summary = {
            **_rec("easy", "rda", True, 3.0, 30.0),
            "seed": t.seed,
            "mode": "lockstep",
            "latency_profile": "paper",
            "lockstep_gaps": gaps,
        }
        write_result(tmp_path, t, summary)
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    assert report["lockstep_gaps"] == {tasks[1].key: 4}
    # an episode stopped from outside is no outcome: it is not taken, and would be run again
    write_result(tmp_path, tasks[0], {**summary, "seed": tasks[0].seed, "state": "aborted"})
    assert load_result(tmp_path, tasks[0], "paper") is None
    assert load_result(tmp_path, tasks[1], "paper") is not None
    # a file cut short, emptied or garbled is no result either: run again, not an error
    for garbage in (b'{"state": "succ', b"", b"\xff\xfe"):
        result_path(tmp_path, tasks[2]).write_bytes(garbage)
        assert load_result(tmp_path, tasks[2], "paper") is None
    write_result(tmp_path, tasks[2], {**summary, "seed": tasks[2].seed, "lockstep_gaps": 0})
    capsys.readouterr()  # (the report-only run's own messages)
    _print(report, json_out=True)  # the JSON on stdout, the warning on stderr
    got = capsys.readouterr()
    assert json.loads(got.out)["lockstep_gaps"] == {tasks[1].key: 4}
    out = " ".join(got.err.split())
    assert "1 episode(s) solved 4 lockstep tick(s) without all of their inputs" in out
    assert tasks[1].key in out and tasks[0].key not in out
    assert f"delete their files in {tmp_path}/episodes" in out


@pytest.mark.parametrize("json_out", [True, False])
def test_a_report_with_failed_episodes_exits_1_after_printing_it(tmp_path, capsys, json_out):
    """A script or CI reading the exit code must not take failed episodes for a result."""
    import typer

    from eamp.experiments.bench import _print

    tasks = plan_exp2(1, methods=["rda"], levels=["easy"])
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    _print(report, json_out=json_out)  # nothing failed: returns
    report["errors"] = [{"task": tasks[0].key, "error": "StackError: the world died"}]
    capsys.readouterr()
    with pytest.raises(typer.Exit) as ended:
        _print(report, json_out=json_out)
    assert ended.value.exit_code == 1
    got = capsys.readouterr()
    assert "1 episode(s) failed" in got.err and "the world died" in got.err
    if json_out:
        assert json.loads(got.out)["errors"] == report["errors"]


def test_a_dead_services_last_error_line_is_found_in_its_log(tmp_path) -> None:
    from eamp.experiments.stack import last_error_line

    log = tmp_path / "controller.log"
    log.write_text("12:00 INFO starting\nerror: bad ControllerSettings: backoff.speed_mps\n")
    assert last_error_line(log) == "error: bad ControllerSettings: backoff.speed_mps"
    log.write_text(
        "error: /tmp/t.toml: invalid controller config:\n1 validation error for ControllerConfig"
        "\nstrategies.creep.[key]\n  Input should be 'cruise'\n"
        '{"level": "INFO", "msg": "stopped"}\n'
    )
    assert last_error_line(log) == (
        "error: /tmp/t.toml: invalid controller config: | 1 validation error for "
        "ControllerConfig | strategies.creep.[key] | Input should be 'cruise'"
    )  # the field it names, not the JSON log record after it
    log.write_text("Traceback (most recent call last):\n  File x\nOverflowError: too big\n\n")
    assert last_error_line(log) == "OverflowError: too big"
    log.write_text("12:00 INFO all fine\n")
    assert last_error_line(log) == "" and last_error_line(tmp_path / "none.log") == ""


def test_the_report_says_when_its_results_come_from_more_than_one_code_version(
    tmp_path, capsys
) -> None:
    """Resuming compares models and settings, not the code: a table that mixes code says so."""
    import dataclasses

    from eamp.experiments.bench import _print

    tasks = [
        dataclasses.replace(t, trace=False) for t in plan_exp2(3, methods=["rda"], levels=["easy"])
    ]
    summary = {"mode": "lockstep", "latency_profile": "paper"}
    for t in tasks:
        rec = {**_rec("easy", "rda", True, 3.0, 30.0), **summary, "seed": t.seed}
        write_result(tmp_path, t, rec, "abc123")
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    assert report["code_versions"] == {"abc123": 3}
    capsys.readouterr()
    _print(report, json_out=True)
    assert "code versions" not in capsys.readouterr().err  # one version: nothing to say

    write_result(tmp_path, tasks[2], rec, "def456")  # (rec: the last task's)
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    assert report["code_versions"] == {"abc123": 2, "def456": 1}
    capsys.readouterr()
    _print(report, json_out=True)
    got = capsys.readouterr()
    assert json.loads(got.out)["code_versions"] == {"abc123": 2, "def456": 1}
    err = " ".join(got.err.split())
    assert f"the results in {tmp_path} come from 2 code versions (abc123: 2, def456: 1)" in err
    assert "run into an empty --out" in err


def test_the_report_says_when_its_results_come_from_more_than_one_platform(
    tmp_path, capsys
) -> None:
    """A directory resumed on another machine mixes numeric platforms: the report says so;
    results stored before platforms were recorded do not count as another one."""
    import dataclasses

    from eamp.experiments.bench import _print
    from eamp.provenance import numeric_platform, platform_label

    tasks = [
        dataclasses.replace(t, trace=False) for t in plan_exp2(3, methods=["rda"], levels=["easy"])
    ]
    summary = {"mode": "lockstep", "latency_profile": "paper"}
    here = numeric_platform()
    other = {**here, "machine": "aarch64", "cpu": "DEFAULT"}
    for t, plat in zip(tasks, (here, here, None), strict=True):
        rec = {**_rec("easy", "rda", True, 3.0, 30.0), **summary, "seed": t.seed}
        write_result(tmp_path, t, rec, "abc123")
        if plat is None:  # as stored before the field existed
            p = result_path(tmp_path, t)
            old = json.loads(p.read_text())
            del old["platform"]
            p.write_text(json.dumps(old))
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    assert report["platforms"] == {platform_label(here): 2, "unknown": 1}
    capsys.readouterr()
    _print(report, json_out=True)
    assert "numeric platforms" not in capsys.readouterr().err

    write_result(tmp_path, tasks[2], rec, "abc123", platform=other)
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    assert report["platforms"] == {platform_label(here): 2, platform_label(other): 1}
    capsys.readouterr()
    _print(report, json_out=True)
    err = " ".join(capsys.readouterr().err.split())
    assert f"the results in {tmp_path} come from 2 numeric platforms" in err
    assert "aarch64/DEFAULT torch" in err


def test_a_figure_that_cannot_be_drawn_is_a_warning_and_the_report_stands(tmp_path, capsys) -> None:
    """The figures come after every result is on disk: one that fails (here an unreadable
    trace) is named in the report and a warning, and the table and the others are written."""
    from eamp.experiments.bench import _print
    from eamp.experiments.results import trace_path

    tasks = plan_exp2(1, methods=["rda", "eamp"], levels=["easy"])  # the first trial: traced
    assert all(t.trace for t in tasks)
    summary = {"mode": "lockstep", "latency_profile": "paper"}
    for t in tasks:
        rec = {**_rec("easy", t.method, True, 3.0, 30.0), **summary, "seed": t.seed}
        write_result(tmp_path, t, rec, "abc123")
        trace_path(tmp_path, t).parent.mkdir(parents=True, exist_ok=True)
        trace_path(tmp_path, t).write_text("not a trace\n")
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    assert list(report["figure_errors"]) == ["traj-easy.png"]
    assert report["figures"] == [str(tmp_path / "exp2.png")]
    assert (tmp_path / "table.md").is_file() and (tmp_path / "exp2.png").is_file()
    capsys.readouterr()
    _print(report, json_out=True)
    err = " ".join(capsys.readouterr().err.split())
    assert "warning: figure traj-easy.png not drawn (" in err


def test_plans_cover_the_paper_grid() -> None:
    t2 = plan_exp2(20)
    assert len(t2) == 240 and len({t.key for t in t2}) == 240
    assert {t.scenario for t in t2} == {"logistics-easy", "logistics-medium", "logistics-hard"}
    assert sum(t.trace for t in t2) == 12  # first trial of each cell: the figures
    t3 = plan_exp3(20)
    assert {t.method for t in t3} == {"ocp", "eamp"} and len(t3) == 40


def test_results_record_the_eamp_settings_but_no_secret() -> None:
    env = {
        "EAMP_STRATEGY_REQUERY_S": "0",
        "EAMP_STRATEGY_TEACHER__API_KEY": "sk-secret",
        "EAMP_API_TOKEN": "t0k",
        "HOME": "/root",
    }
    assert user_settings(env) == {"EAMP_STRATEGY_REQUERY_S": "0"}
    # inside a value: a JSON block's secret fields and a URL's credentials; a limit is kept
    block = '{"provider": "openai", "api_key": "sk-secret", "max_tokens": 64}'
    env = {
        "EAMP_STRATEGY_TEACHER": block,
        "EAMP_TRIGGER_OPENAI_BASE_URL": "http://u:pw@127.0.0.1:9/v1",
        "EAMP_TRIGGER_MAX_NEW_TOKENS": "8",
    }
    assert user_settings(env) == {
        "EAMP_STRATEGY_TEACHER": '{"provider": "openai", "api_key": "***", "max_tokens": 64}',
        "EAMP_TRIGGER_MAX_NEW_TOKENS": "8",
        "EAMP_TRIGGER_OPENAI_BASE_URL": "http://***@127.0.0.1:9/v1",
    }
    # the block is parsed before URLs are masked: an "@" further on does not join two fields
    block = '{"base_url": "https://h", "extra_body": {"user": "me@x.org"}, "api_key": "sk-1"}'
    got = json.loads(user_settings({"EAMP_STRATEGY_TEACHER": block})["EAMP_STRATEGY_TEACHER"])
    assert got == {"base_url": "https://h", "extra_body": {"user": "me@x.org"}, "api_key": "***"}
    same = '{"base_url": "https://h", "model": "m@v1"}'
    assert user_settings({"EAMP_STRATEGY_TEACHER": same}) == {"EAMP_STRATEGY_TEACHER": same}


@pytest.mark.timeout(300)
@pytest.mark.slow
def test_the_runner_resumes_from_the_results_already_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("EAMP_STRATEGY_REQUERY_S", "0")  # recorded with each result

    def run(trials: int) -> dict:
        tasks = plan_exp2(trials, methods=["rda"], levels=["easy"], time_limit_s=2.0)
        return run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False)

    first = run(1)
    assert first["episodes_run_now"] == 1 and not first["errors"]
    (t0,) = plan_exp2(1, methods=["rda"], levels=["easy"], time_limit_s=2.0)
    stored = result_path(tmp_path, t0).read_bytes()
    assert json.loads(stored)["settings"]["EAMP_STRATEGY_REQUERY_S"] == "0"
    assert json.loads(stored)["controller_config"] == controller_fingerprint()
    second = run(2)
    assert second["episodes_resumed"] == 1 and second["episodes_run_now"] == 1
    assert result_path(tmp_path, t0).read_bytes() == stored  # not run again
    assert second["rows"][0]["n"] == 2 and second["episodes_missing"] == 0
    tasks = plan_exp2(2, methods=["rda"], levels=["easy"], time_limit_s=2.0)
    assert pending(tasks, tmp_path, "paper") == []
    assert len(pending(tasks, tmp_path, "measured")) == 2  # another profile: not the same run
    assert json.loads((tmp_path / "rows.json").read_text()) == second["rows"]
    assert (tmp_path / "table.md").read_text().count("| Easy | RDA |") == 1
    assert (tmp_path / "traj-easy.png").is_file()
    # other settings: the stored results are run again, not mixed in
    monkeypatch.setenv("EAMP_STRATEGY_REQUERY_S", "1.5")
    third = run(1)
    assert third["episodes_stale"] == 1 and third["episodes_run_now"] == 1
    assert (
        json.loads(result_path(tmp_path, t0).read_text())["settings"]["EAMP_STRATEGY_REQUERY_S"]
        == "1.5"
    )


def test_a_result_resumes_only_with_the_same_models_and_settings() -> None:
    from eamp.experiments.results import Provenance

    now = Provenance(
        {"gate": "g1", "student": "s1"},
        {
            "EAMP_STRATEGY_REQUERY_S": "0",
            "EAMP_ZENOH__CONNECT": "a",
            "EAMP_WORLD_LOG_LEVEL": "info",
        },
    )
    same = {
        "models": {"gate": "g1", "student": "s1"},
        "settings": {"EAMP_STRATEGY_REQUERY_S": "0"},
        "metrics_version": METRICS_VERSION,
    }
    assert now.differs(same, "eamp") is None  # bus address and log level do not matter
    # a result measured with older metric definitions (none stored: the first) is run again
    assert now.differs({**same, "metrics_version": 1}, "rda") == (
        f"metrics version 1 (now {METRICS_VERSION})"
    )
    old = {k: v for k, v in same.items() if k != "metrics_version"}
    assert now.differs(old, "rda") == f"metrics version 1 (now {METRICS_VERSION})"
    other_student = {**same, "models": {"gate": "g1", "student": "s0"}}
    assert "student s0 (now s1)" in now.differs(other_student, "pcs")
    assert now.differs(other_student, "rda") is None  # RDA loads no model
    other_gate = {**same, "models": {"gate": "g0", "student": "s1"}}
    assert now.differs(other_gate, "ocp") is None and "gate" in now.differs(other_gate, "eamp")
    ablation = {**same, "settings": {}}
    assert now.differs(ablation, "rda") == "EAMP_STRATEGY_REQUERY_S=None (now '0')"
    # a model path is compared by its file's hash (above), knobs the stack sets are its own
    neutral = {
        **same,
        "settings": {
            "EAMP_STRATEGY_REQUERY_S": "0",
            "EAMP_TRIGGER_CHECKPOINT": "/elsewhere/gate.pt",
            "EAMP_STRATEGY_TORCH_THREADS": "4",
            "EAMP_WORLD_CAMERA": "stream",
            "EAMP_TRIGGER_POLICY": "none",
        },
    }
    assert now.differs(neutral, "rda") is None


def test_a_result_resumes_only_with_the_same_plugin_code(tmp_path, monkeypatch) -> None:
    from eamp.experiments.results import Provenance
    from eamp.provenance import model_fingerprint

    (tmp_path / "eamp_test_digest_plugin.py").write_text("RADIUS_M = 10.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("EAMP_PLUGINS", "eamp_test_digest_plugin")
    first = model_fingerprint()  # found by path, not imported
    assert first["plugin:eamp_test_digest_plugin"] and "eamp_test_digest_plugin" not in sys.modules
    assert first["plugin:eamp_test_digest_plugin"] != model_fingerprint().get("plugin:x")
    stored = {"models": first, "settings": {}, "metrics_version": METRICS_VERSION}
    assert Provenance(model_fingerprint(), {}).differs(stored, "rda") is None
    (tmp_path / "eamp_test_digest_plugin.py").write_text("RADIUS_M = 30.0\n")  # edited
    why = Provenance(model_fingerprint(), {}).differs(stored, "rda")
    assert why is not None and why.startswith("plugin:eamp_test_digest_plugin ")
    # a result from before the digests is not compared on them (as for scenario digests)
    before = {**stored, "models": {"gate": first["gate"], "student": first["student"]}}
    assert Provenance(model_fingerprint(), {}).differs(before, "rda") is None
    monkeypatch.delitem(sys.modules, "eamp_test_digest_plugin", raising=False)


def test_a_result_resumes_only_with_the_same_local_vlm_adapter(tmp_path, monkeypatch) -> None:
    """An adapter retrained into the same directory is another student: the path (a
    setting) is the same, so its content decides."""
    from eamp.experiments.results import Provenance
    from eamp.provenance import model_fingerprint

    adapter = tmp_path / "lora-adapter"
    adapter.mkdir()
    (adapter / "adapter_config.json").write_text("{}")
    (adapter / "adapter_model.safetensors").write_bytes(b"weights one")
    monkeypatch.setenv("EAMP_STRATEGY_ADAPTER_PATH", str(adapter))
    first = model_fingerprint()
    assert first["student_adapter"] and "student_vlm" not in first  # only what is named
    stored = {"models": first, "settings": {}, "metrics_version": METRICS_VERSION}
    assert Provenance(model_fingerprint(), {}).differs(stored, "eamp") is None
    (adapter / "adapter_model.safetensors").write_bytes(b"weights two")  # retrained
    why = Provenance(model_fingerprint(), {}).differs(stored, "eamp")
    assert why is not None and why.startswith("student_adapter ")
    assert Provenance(model_fingerprint(), {}).differs(stored, "rda") is None  # never asks
    # a result from before the digests is not compared on them (as for plug-ins)
    before = {**stored, "models": {"gate": first["gate"], "student": first["student"]}}
    assert Provenance(model_fingerprint(), {}).differs(before, "eamp") is None


def test_a_result_resumes_only_under_the_same_controller_configuration(tmp_path) -> None:
    from eamp.experiments.results import Provenance
    from services.controller.config import DEFAULT_TEMPLATES

    shipped = controller_fingerprint({})
    edited = tmp_path / "templates.toml"
    edited.write_text(
        DEFAULT_TEMPLATES.read_text(encoding="utf-8").replace(
            "emergency_decel_mps2 = 6.0", "emergency_decel_mps2 = 3.0"
        ),
        encoding="utf-8",
    )
    other = controller_fingerprint({"EAMP_CONTROLLER_TEMPLATES": str(edited)})
    assert shipped is not None and other is not None and other != shipped
    assert controller_fingerprint({"EAMP_CONTROLLER_TEMPLATES": str(tmp_path / "no.toml")}) is None
    now = Provenance({"gate": "g", "student": "s"}, {}, shipped)
    rec = {"models": {"gate": "g", "student": "s"}, "settings": {}, "controller_config": shipped}
    rec["metrics_version"] = METRICS_VERSION
    assert now.differs(rec, "rda") is None
    assert now.differs({**rec, "controller_config": other}, "rda") == (
        f"controller config {other} (now {shipped})"
    )
    assert "controller config None" in now.differs({**rec, "controller_config": None}, "rda")


def test_a_result_resumes_only_with_the_same_scenario_content(tmp_path) -> None:
    """An edited scenario file under the same path is another scenario: its stored results
    are run again, as an edited controller file's are."""
    from eamp.experiments.results import Provenance
    from eamp.provenance import scenario_fingerprint
    from services.world.scenarios import SCENARIO_DIR

    f = tmp_path / "mine.toml"
    text = (SCENARIO_DIR / "logistics-easy.toml").read_text(encoding="utf-8")
    f.write_text(text, encoding="utf-8")
    first = scenario_fingerprint(str(f))
    assert first == scenario_fingerprint("logistics-easy")  # content, not path or name
    now = Provenance({"gate": "g", "student": "s"}, {}, controller_fingerprint({}))
    rec = {"models": {"gate": "g", "student": "s"}, "settings": {}}
    rec["controller_config"] = now.controller
    rec["metrics_version"] = METRICS_VERSION
    assert now.differs({**rec, "scenario_digest": first}, "rda", str(f)) is None
    assert now.differs(rec, "rda", str(f)) is None  # a result from before the digest
    edited = tmp_path / "edited.toml"
    edited.write_text(text.replace("speed_limit_mps = ", "speed_limit_mps = 0.5 + "), "utf-8")
    assert scenario_fingerprint(str(edited)) is None  # not TOML any more: it does not load
    edited.write_text(text.replace("time_limit_s = 90", "time_limit_s = 61"), encoding="utf-8")
    why = now.differs({**rec, "scenario_digest": first}, "rda", str(edited))
    assert why is not None and why.startswith(f"scenario {edited} {first} (now ")


def _bench(args: list[str]):
    from typer.testing import CliRunner

    from eamp.cli import app

    return CliRunner().invoke(app, ["bench", *args])


def test_report_only_refuses_an_empty_or_foreign_directory_and_leaves_it_alone(tmp_path):
    missing = tmp_path / "typo"
    res = _bench(["exp2", "--report-only", "--out", str(missing)])
    assert res.exit_code == 2 and "holds no episodes" in " ".join(res.output.split())
    assert not missing.exists()  # nothing created
    (task,) = plan_exp3(1, methods=["eamp"])
    write_result(tmp_path / "b3", task, {**_rec("", "eamp", True, 2.0, 30.0), "seed": task.seed})
    (tmp_path / "b3" / "table.md").write_text("the exp3 table\n")
    res = _bench(["exp2", "--report-only", "--out", str(tmp_path / "b3")])
    assert res.exit_code == 2, res.output
    assert "holds results of exp3 (1), not of exp2" in " ".join(res.output.split())
    assert (tmp_path / "b3" / "table.md").read_text() == "the exp3 table\n"
    res = _bench(["exp3", "--report-only", "--methods", "nosuch", "--out", str(tmp_path / "b3")])
    assert res.exit_code == 2 and "nosuch" in res.output


@pytest.mark.parametrize("option", ["--methods", "--levels"])
def test_an_empty_name_list_is_refused(option):
    res = _bench(["exp2", option, ",", "--out", "unused"])
    assert res.exit_code == 2 and "no name in ','" in " ".join(res.output.split())


def test_a_name_given_twice_is_planned_once():
    from eamp.experiments.bench import _names

    assert _names("eamp, EAMP,ocp", ("x",), "--methods") == ["eamp", "ocp"]
    assert _names(None, ("rda", "ocp"), "--methods") == ["rda", "ocp"]


def test_a_run_that_leaves_planned_episodes_without_a_result_exits_1(tmp_path, capsys):
    """A killed worker loses its episode without an error record: the exit code says so."""
    import typer

    from eamp.experiments.bench import _print

    tasks = plan_exp2(1, methods=["rda"], levels=["easy"])
    report = run_experiment("exp2", tasks, tmp_path, 1, "paper", show_progress=False, run=False)
    assert report["episodes_missing"] == 1
    _print(report, json_out=True)  # a report of what is there: a partial table is fine
    report["report_only"] = False  # the same, after a run that was to run it
    capsys.readouterr()
    with pytest.raises(typer.Exit) as ended:
        _print(report, json_out=True)
    assert ended.value.exit_code == 1
    assert "1 of 1 planned episode(s) have no result" in " ".join(capsys.readouterr().err.split())


def _descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (read from /proc: no ps needed)."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out: set[int] = set()
    todo = [pid]
    while todo:
        for k in kids.get(todo.pop(), []):
            if k not in out:
                out.add(k)
                todo.append(k)
    return out


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_on_the_whole_group_stops_the_bench_in_one_line(tmp_path: Path) -> None:
    """A terminal's Ctrl-C reaches every process of the group, workers too, and the bench's
    SIGTERM follows: the workers stop their stacks once, without a wall of tracebacks, and
    nothing outlives the bench."""
    import os
    import signal
    import time

    from tests.support.processes import eamp_in_own_group

    cmd = ["bench", "exp2", "--levels", "easy"]
    cmd += ["--methods", "rda", "--trials", "2", "--workers", "1", "--no-pin"]
    cmd += ["--out", str(tmp_path)]
    with eamp_in_own_group(*cmd) as p:
        deadline = time.monotonic() + 120
        seen: set[int] = set()
        started = tmp_path / "logs" / "worker0" / "world.log"
        # router, worker and its four services, and an episode under way
        while time.monotonic() < deadline and not (len(seen) >= 6 and started.is_file()):
            seen |= _descendants(p.pid)
            time.sleep(0.2)
        assert len(seen) >= 6 and started.is_file(), "the bench's stack did not come up"
        time.sleep(1.0)
        seen |= _descendants(p.pid)
        os.killpg(p.pid, signal.SIGINT)
        err = p.communicate(timeout=60)[1]
    deadline = time.monotonic() + 30
    while (
        left := {q for q in seen if Path(f"/proc/{q}").exists()}
    ) and time.monotonic() < deadline:
        time.sleep(0.2)
    for q in left:  # zombies of a reaped parent are gone by now; report the others
        with contextlib.suppress(OSError):
            os.kill(q, signal.SIGKILL)
    assert not left, f"still running after Ctrl-C: {left}"
    assert p.returncode == 130, err[-3000:]
    assert "interrupted; finished episodes are kept" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
