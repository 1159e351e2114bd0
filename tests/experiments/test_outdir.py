"""The ``--out`` folder: one writer at a time, and nothing of an earlier run kept beside a
new one."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from eamp.experiments.outdir import OutDirBusyError, claimed, clear_earlier_run


def test_a_folder_held_by_one_command_is_refused_to_another(tmp_path: Path) -> None:
    import os

    out = tmp_path / "out"
    busy = rf"another eamp command \(pid {os.getpid()}\)"
    with claimed(out):
        with pytest.raises(OutDirBusyError, match=busy), claimed(out):
            pass
        args = ["--scenario", "logistics-easy", "--method", "rda", "--out", str(out)]
        p = subprocess.run(
            [sys.executable, "-m", "eamp", "run", *args],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert p.returncode == 2, p.stderr[-2000:]
        assert "is writing there; wait for it to end or give another --out" in p.stderr
    with claimed(out):  # released when the holder ends
        pass


def test_an_earlier_runs_files_are_removed_and_nothing_else(tmp_path: Path) -> None:
    (tmp_path / "logs").mkdir()
    copy = tmp_path / "piped.toml"
    prov = {"provenance": {"scenario_copy": str(copy)}}
    (tmp_path / "metrics.json").write_text(json.dumps(prov))
    for name in ("trace.jsonl", "bev.png", "speed.png", "logs/world.log", "piped.toml", "notes.md"):
        (tmp_path / name).write_text("x")
    assert clear_earlier_run(tmp_path)
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == [
        "logs",
        "notes.md",
    ]
    assert not clear_earlier_run(tmp_path)  # nothing left of a run
