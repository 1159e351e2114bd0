"""A failure of the user's input or environment ends in one ``error:`` line; a bug keeps
its traceback (shared.cli)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from eamp.figures import json_safe
from shared.bus import BusUnavailableError
from shared.cli import one_line
from shared.plugins import PluginError
from shared.settings import SettingsError


class _Limit(BaseModel):
    time_limit_s: float


def test_errors_of_the_input_or_environment_are_one_line_and_bugs_are_not(tmp_path) -> None:
    assert one_line(SettingsError("bad EAMP_X")) == ("bad EAMP_X", 2)
    assert one_line(BusUnavailableError("cannot join the Zenoh bus")) == (
        "cannot join the Zenoh bus",
        1,
    )
    assert one_line(PluginError("no module eamp_mine"))[1] == 2  # an ImportError of ours
    try:
        (tmp_path / "a-file").write_text("")
        (tmp_path / "a-file" / "sub").mkdir()
    except OSError as exc:
        assert one_line(exc) == (f"Not a directory: {tmp_path / 'a-file' / 'sub'}", 1)
    try:
        _Limit(time_limit_s="soon")
    except ValidationError as exc:
        message, status = one_line(exc)
        assert status == 2 and message.startswith("_Limit: time_limit_s: Input should be")
    # not ours, or not of the input: a bug, whose traceback is shown
    assert one_line(ValueError("numpy said so")) is None
    assert one_line(KeyError("speed")) is None
    assert one_line(RuntimeError("boom")) is None


def test_nan_is_written_as_null_so_the_json_is_json() -> None:
    got = json_safe({"p50": math.nan, "rows": [{"x": math.inf}, 1.5], "n": 0})
    assert got == {"p50": None, "rows": [{"x": None}, 1.5], "n": 0}


def _eamp(*args: str, **extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "EAMP_ZENOH__MULTICAST": "false", **extra}
    return subprocess.run(
        [sys.executable, "-m", "eamp", *args], env=env, capture_output=True, text=True, timeout=120
    )


def test_a_router_that_cannot_listen_says_so_in_one_line() -> None:
    p = _eamp("router", "--listen", "tcp/127.0.0.1:99999")
    assert p.returncode == 1
    assert p.stderr.startswith("error: cannot open a Zenoh router listening on tcp/127.0.0.1:99999")
    assert "Traceback" not in p.stderr and len(p.stderr.splitlines()) == 1
    p = _eamp("router", "--listen", "tcp/127.0.0.1:99999", EAMP_TRACEBACK="1")
    assert p.returncode == 1 and "Traceback" in p.stderr and "BusUnavailableError" in p.stderr


def test_sigterm_stops_a_command_and_the_processes_it_started() -> None:
    """SIGTERM is Ctrl-C for `eamp`: `eamp up` stops its router and services on it."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "EAMP_ZENOH__MULTICAST": "false"}
    p = subprocess.Popen(
        [sys.executable, "-m", "eamp", "up", "--endpoint", f"tcp/127.0.0.1:{port}"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    time.sleep(3)
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        pytest.fail("eamp up did not stop on SIGTERM")
    left = subprocess.run(
        ["pgrep", "-g", str(p.pid)], capture_output=True, text=True
    ).stdout.split()
    if left:
        os.killpg(p.pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"


@pytest.mark.parametrize("path", [Path("/proc/no-such-dir/x.png")])
def test_an_out_that_cannot_be_created_is_one_line(path: Path) -> None:
    p = _eamp("scenario", "show", "logistics-easy", "--out", str(path))
    assert p.returncode == 1 and p.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "Traceback" not in p.stderr
