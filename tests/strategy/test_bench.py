"""``eamp bench strategy --json`` runs end to end and reports every figure (values not judged)."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_strategy_json(student_ckpt):
    cmd = [
        sys.executable,
        "-m",
        "eamp",
        "bench",
        "strategy",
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
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    for key in ("rest_p50_ms", "rest_p99_ms", "rps", "model_p50_ms", "http_overhead_ms"):
        assert isinstance(res[key], float) and res[key] > 0, key
    assert res["rest_p99_ms"] >= res["rest_p50_ms"]
    assert res["student"].startswith("given:") and res["requests"] == 10
    assert "requests from 2 concurrent clients" in r.stderr
