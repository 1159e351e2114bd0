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


def _earlier_run(out: Path, copy: Path) -> None:
    (out / "logs").mkdir(parents=True)
    prov = {"provenance": {"metrics_version": 2, "scenario_copy": str(copy)}}
    (out / "metrics.json").write_text(json.dumps(prov))
    for name in ("trace.jsonl", "bev.png", "speed.png", "logs/world.log", "piped.toml", "notes.md"):
        (out / name).write_text("x")


def _left(out: Path) -> list[str]:
    return sorted(str(p.relative_to(out)) for p in out.rglob("*"))


def test_an_earlier_runs_files_are_removed_and_nothing_else(tmp_path: Path) -> None:
    _earlier_run(tmp_path, tmp_path / "piped.toml")
    assert clear_earlier_run(tmp_path)
    assert _left(tmp_path) == ["logs", "notes.md"]
    assert not clear_earlier_run(tmp_path)  # nothing left of a run


def test_the_kept_scenario_copy_being_run_again_stays(tmp_path: Path) -> None:
    _earlier_run(tmp_path, tmp_path / "piped.toml")
    assert clear_earlier_run(tmp_path, running=tmp_path / "piped.toml")
    assert _left(tmp_path) == ["logs", "notes.md", "piped.toml"]


def test_a_folder_no_eamp_command_wrote_is_left_alone(tmp_path: Path) -> None:
    """``--out .`` in a folder of the user's own: their metrics.json and bev.png stay."""
    (tmp_path / "metrics.json").write_text('{"accuracy": 0.9}')
    (tmp_path / "bev.png").write_text("x")
    assert not clear_earlier_run(tmp_path)
    assert _left(tmp_path) == ["bev.png", "metrics.json"]
    with claimed(tmp_path) as used_before:
        assert not used_before
    with claimed(tmp_path) as used_before:  # the second eamp command here
        assert used_before and clear_earlier_run(tmp_path, used_before=used_before)
    assert _left(tmp_path) == [".eamp.lock"]
