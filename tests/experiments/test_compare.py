"""``eamp bench compare``: two result directories of real bench runs, episode by episode."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from eamp.cli import app
from eamp.experiments.bench import plan_exp2, run_experiment
from eamp.experiments.compare import compare_episodes, load_episodes
from eamp.experiments.results import result_path
from eamp.provenance import KERNEL_VARS

runner = CliRunner()


@pytest.fixture(scope="module")
def real_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One short real episode (RDA, easy, 2 s), written by the bench runner itself."""
    out = tmp_path_factory.mktemp("bench-a")
    tasks = plan_exp2(1, methods=["rda"], levels=["easy"], time_limit_s=2.0)
    report = run_experiment("exp2", tasks, out, 1, "paper", show_progress=False)
    assert report["episodes_run_now"] == 1 and not report["errors"]
    return out


def _edit(out: Path, **changes: object) -> None:
    (task,) = plan_exp2(1, methods=["rda"], levels=["easy"], time_limit_s=2.0)
    p = result_path(out, task)
    rec = json.loads(p.read_text())
    rec.update(changes)
    p.write_text(json.dumps(rec))


def test_a_copy_is_identical_and_passes_fail_on_change(real_run: Path, tmp_path: Path) -> None:
    b = tmp_path / "b"
    shutil.copytree(real_run, b)
    res = runner.invoke(app, ["bench", "compare", str(real_run), str(b), "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert (rep["common"], rep["identical"], rep["changed"]) == (1, 1, [])
    assert rep["provenance_a"] == rep["provenance_b"]
    strict = ["bench", "compare", str(real_run), str(b), "--fail-on-change"]
    assert runner.invoke(app, strict).exit_code == 0


def test_a_changed_outcome_is_named_and_fails_on_change(real_run: Path, tmp_path: Path) -> None:
    b = tmp_path / "b"
    shutil.copytree(real_run, b)
    before = next(iter(load_episodes(real_run).values()))
    _edit(b, ftime=before["ftime"] + 0.05, state="success", success=True)
    res = runner.invoke(app, ["bench", "compare", str(real_run), str(b), "--json"])
    rep = json.loads(res.stdout)
    (ch,) = rep["changed"]
    assert ch["episode"] == "easy-rda-s0"
    assert ch["fields"]["ftime"] == [before["ftime"], before["ftime"] + 0.05]
    (cell,) = rep["cells"]
    assert cell["changed"] == 1 and cell["success_b"] == 1
    assert cell["success_a"] == int(bool(before["success"]))
    strict = ["bench", "compare", str(real_run), str(b), "--fail-on-change"]
    res = runner.invoke(app, strict)
    assert res.exit_code == 1 and "easy-rda-s0" in res.output
    # a tolerance larger than the change accepts the float, not the state
    loose = compare_episodes(load_episodes(real_run), load_episodes(b), rtol=0.5)
    assert set(loose["changed"][0]["fields"]) == {"state", "success"}


def test_every_metric_counts_not_a_chosen_few(real_run: Path, tmp_path: Path) -> None:
    b = tmp_path / "b"
    shutil.copytree(real_run, b)
    before = next(iter(load_episodes(real_run).values()))
    _edit(b, watchdog_stops=before["watchdog_stops"] + 1, wall_s=before["wall_s"] + 9.0)
    (ch,) = compare_episodes(load_episodes(real_run), load_episodes(b))["changed"]
    assert set(ch["fields"]) == {"watchdog_stops"}  # wall time is not an outcome


def test_a_metric_only_one_side_has_is_named_not_counted_as_a_change(
    real_run: Path, tmp_path: Path
) -> None:
    b = tmp_path / "b"
    shutil.copytree(real_run, b)
    (task,) = plan_exp2(1, methods=["rda"], levels=["easy"], time_limit_s=2.0)
    p = result_path(b, task)
    rec = json.loads(p.read_text())
    del rec["road_departures"]  # as stored before the metric existed
    p.write_text(json.dumps(rec))
    report = compare_episodes(load_episodes(real_run), load_episodes(b))
    assert report["identical"] == 1 and not report["changed"]
    assert report["fields_not_compared"] == ["road_departures"]
    res = runner.invoke(app, ["bench", "compare", str(real_run), str(b), "--fail-on-change"])
    assert res.exit_code == 0 and "road_departures" in res.output


def test_other_conditions_are_not_compared(real_run: Path, tmp_path: Path) -> None:
    b = tmp_path / "b"
    shutil.copytree(real_run, b)
    _edit(b, latency_profile="measured")
    rep = compare_episodes(load_episodes(real_run), load_episodes(b))
    assert rep["identical"] == 0 and rep["changed"] == []
    (item,) = rep["incomparable"]
    assert item["conditions"] == {"latency_profile": ["paper", "measured"]}


def test_episodes_on_one_side_only_are_listed(real_run: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    (empty / "episodes").mkdir(parents=True)
    rep = compare_episodes(load_episodes(real_run), load_episodes(empty))
    assert rep["common"] == 0 and rep["only_a"] == ["easy-rda-s0"] and rep["only_b"] == []
    strict = ["bench", "compare", str(real_run), str(empty), "--fail-on-change"]
    assert runner.invoke(app, strict).exit_code == 1  # nothing compared is no pass
    assert runner.invoke(app, [*strict, "--allow-missing"]).exit_code == 0
    alone = runner.invoke(app, [*strict[:-1], "--allow-missing"])  # would change nothing
    assert alone.exit_code == 2 and "only has an effect with --fail-on-change" in alone.output


def test_episodes_are_listed_in_seed_order() -> None:
    keys = ["hard-eamp-s10", "hard-eamp-s2", "easy-rda-s1"]
    recs = {k: {} for k in keys}
    rep = compare_episodes(recs, {})
    assert rep["only_a"] == ["easy-rda-s1", "hard-eamp-s2", "hard-eamp-s10"]


def test_bad_directories_and_files_are_named(real_run: Path, tmp_path: Path) -> None:
    res = runner.invoke(app, ["bench", "compare", str(real_run), str(tmp_path / "nowhere")])
    assert res.exit_code == 2 and "no episodes/ folder" in res.output
    b = tmp_path / "b"
    shutil.copytree(real_run, b)
    (b / "episodes" / "easy-rda-s1.json").write_text("{not json")
    res = runner.invoke(app, ["bench", "compare", str(real_run), str(b)])
    assert res.exit_code == 2 and "easy-rda-s1.json" in res.output
    (b / "episodes" / "easy-rda-s1.json").write_text('{"state": "success"}')
    res = runner.invoke(app, ["bench", "compare", str(real_run), str(b)])
    assert res.exit_code == 2 and "missing" in res.output and "task_group" in res.output


def test_another_numeric_platform_is_shown_not_counted_as_a_change(
    real_run: Path, tmp_path: Path
) -> None:
    """Floats may round otherwise on another CPU or library build: compare says where each
    side ran, and an identical episode from another platform is still identical."""
    (rec,) = load_episodes(real_run).values()
    here = rec["platform"]
    assert here["machine"] and here["cpu"] != "" and here["torch"].startswith("2.13.0")
    b = tmp_path / "b"
    shutil.copytree(real_run, b)
    other = "AVX2" if here["cpu"] == "AVX512" else "AVX512"  # (this machine's may be either)
    _edit(b, platform={**here, "cpu": other})
    res = runner.invoke(app, ["bench", "compare", str(real_run), str(b), "--json"])
    rep = json.loads(res.stdout)
    assert rep["identical"] == 1 and rep["other_platforms"] is True
    kernels = "".join(f" {k}={here[k]}" for k in KERNEL_VARS if k in here)  # (set here or not)
    assert rep["provenance_b"]["platform"] == [
        f"{here['machine']}/{other} torch {here['torch']} casadi {here['casadi']} "
        f"numpy {here['numpy']} python {here['python']}{kernels}"
    ]
    text = " ".join(runner.invoke(app, ["bench", "compare", str(real_run), str(b)]).output.split())
    assert "A and B ran on other numeric platforms" in text and f"/{other} torch" in text
    # a result stored before platforms were recorded is not taken for another one
    _edit(b, platform=None)
    rep = json.loads(
        runner.invoke(app, ["bench", "compare", str(real_run), str(b), "--json"]).stdout
    )
    assert rep["provenance_b"]["platform"] == ["unknown"] and rep["other_platforms"] is False
