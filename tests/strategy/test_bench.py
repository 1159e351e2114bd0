"""``eamp bench strategy --json`` runs end to end and reports every figure (values not judged)."""

from __future__ import annotations

import json

import typer
from typer.testing import CliRunner

from services.strategy.bench import bench_strategy


def test_bench_strategy_json(student_ckpt):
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
    for key in ("rest_p50_ms", "rest_p99_ms", "rps", "model_p50_ms", "http_overhead_ms"):
        assert isinstance(res[key], float) and res[key] > 0, key
    assert res["rest_p99_ms"] >= res["rest_p50_ms"]
    assert res["student"].startswith("given:") and res["requests"] == 10
    assert res["concurrency"] == 2
