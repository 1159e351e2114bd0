"""``eamp scenario list|show`` and the bench's result shape (no timing asserted)."""

from __future__ import annotations

import json

from PIL import Image
from typer.testing import CliRunner

from services.world.bench import run_bench
from services.world.cli import app
from services.world.scenarios import list_scenarios

runner = CliRunner()


def test_scenario_list():
    res = runner.invoke(app, ["list"])
    assert res.exit_code == 0
    for name in list_scenarios():
        assert name in res.output


def test_scenario_show_writes_bev_png(tmp_path):
    out = tmp_path / "bev.png"
    cam = tmp_path / "cam.png"
    res = runner.invoke(
        app,
        [
            "show",
            "logistics-hard",
            "--seed",
            "2",
            "--out",
            str(out),
            "--at-s",
            "1",
            "--camera",
            str(cam),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "jaywalk" in res.output and "scooter-1" in res.output
    assert Image.open(out).size[0] > 300
    assert Image.open(cam).size == (640, 480)


def test_scenario_list_json_has_every_shipped_scenario():
    res = runner.invoke(app, ["list", "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)["scenarios"]
    assert [r["name"] for r in rows] == list_scenarios()
    assert {r["name"]: r["variants"] for r in rows}["keyframes"] > 1


def test_scenario_show_json_is_the_text_as_one_object(tmp_path):
    args = ["show", "logistics-hard", "--seed", "2", "--out", str(tmp_path)]
    text = runner.invoke(app, args)
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    draw = json.loads(res.stdout)  # one object, nothing else on stdout
    assert (draw["scenario"], draw["seed"], draw["bev"]) == (
        "logistics-hard",
        2,
        str(tmp_path / "logistics-hard-s2.png"),
    )
    names = {a["name"] for a in draw["agents"]}
    assert "scooter-1" in names and all(f" {n} " in text.output for n in names)
    kinds = [x["kind"] for x in draw["anomalies"]]
    assert "jaywalk" in kinds and len(kinds) == text.output.count("  anomaly ")
    assert "camera" not in draw


def test_scenario_show_writes_under_runs_by_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not into the working tree's root
    res = runner.invoke(app, ["show", "logistics-easy", "--seed", "3"])
    assert res.exit_code == 0, res.output
    assert Image.open(tmp_path / "runs" / "scenarios" / "logistics-easy-s3.png").size[0] > 300
    assert [p.name for p in tmp_path.iterdir()] == ["runs"]


def test_scenario_show_bad_name():
    res = runner.invoke(app, ["show", "nope"])
    assert res.exit_code == 2


def test_bench_reports_the_three_figures():
    res = run_bench(ticks=20, renders=5, scenario="logistics-easy", episode_ticks=40)
    assert res["agents"] == 30
    for key in ("step_ms_p50", "render_ms_p50", "realtime_factor"):
        assert res[key] > 0
    json.dumps(res)


def test_eamp_cli_mounts_the_commands():
    from eamp.cli import app as eamp_app

    res = runner.invoke(eamp_app, ["scenario", "list"])
    assert res.exit_code == 0 and "highway-brake" in res.output
    res = runner.invoke(eamp_app, ["bench", "world", "--help"])
    assert res.exit_code == 0 and "--json" in res.output
