"""``eamp bench strategy --json`` runs end to end and reports every figure (values not judged)."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from services.strategy.bench import bench_strategy


def test_bench_strategy_json(student_ckpt, tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where its scratch goes
    app = typer.Typer()
    app.command()(bench_strategy)
    args = [
        "--json",
        "--n",
        "10",
        "--n-concurrent",
        "8",
        "--concurrency",
        "2",
        "--checkpoint",
        str(student_ckpt),
    ]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("rest_p50_ms", "rest_p99_ms", "rps", "model_p50_ms"):
        assert isinstance(res[key], float) and res[key] > 0, key
    # a difference of two separately measured p50s: its sign depends on machine load, so the
    # test checks its definition, not its value
    overhead = res["rest_p50_ms"] - res["model_p50_ms"]
    assert res["http_overhead_ms"] == pytest.approx(overhead, abs=0.002)
    assert res["rest_p99_ms"] >= res["rest_p50_ms"]
    assert res["student"].startswith("given:") and res["requests"] == 10
    assert res["concurrency"] == 2
    assert not list(tmp_path.glob("eamp-bench-strategy-*"))  # its scratch is removed
