"""A failure of the user's input or environment ends in one ``error:`` line; a bug keeps
its traceback (shared.cli)."""

from __future__ import annotations

import json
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
from tests.conftest import free_port
from tests.support.processes import eamp_in_own_group


class _Limit(BaseModel):
    time_limit_s: float


def test_errors_of_the_input_or_environment_are_one_line_and_bugs_are_not(tmp_path) -> None:
    assert one_line(SettingsError("bad EAMP_X")) == ("bad EAMP_X", 2)
    assert one_line(BusUnavailableError("cannot join the Zenoh bus")) == (
        "cannot join the Zenoh bus",
        1,
    )
    assert one_line(PluginError("no module eamp_mine"))[1] == 2  # an ImportError of ours
    (tmp_path / "a-file").write_text("")
    with pytest.raises(OSError) as raised:
        (tmp_path / "a-file" / "sub").mkdir()
    assert one_line(raised.value) == (f"Not a directory: {tmp_path / 'a-file' / 'sub'}", 1)
    # not ours, or not of the input: a bug, whose traceback is shown; a bare pydantic error
    # too (where a model validates the user's input, the project wraps it in its own error)
    with pytest.raises(ValidationError) as invalid:
        _Limit(time_limit_s="soon")
    assert one_line(invalid.value) is None
    assert one_line(ValueError("numpy said so")) is None
    assert one_line(KeyError("speed")) is None
    assert one_line(RuntimeError("boom")) is None


def test_nan_is_written_as_null_so_the_json_is_json() -> None:
    got = json_safe({"p50": math.nan, "rows": [{"x": math.inf}, 1.5], "n": 0})
    assert got == {"p50": None, "rows": [{"x": None}, 1.5], "n": 0}


def _eamp(*args: str, timeout_s: float = 120, **extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "EAMP_ZENOH__MULTICAST": "false", **extra}
    return subprocess.run(
        [sys.executable, "-m", "eamp", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def test_a_router_that_cannot_listen_says_so_in_one_line() -> None:
    p = _eamp("router", "--listen", "tcp/127.0.0.1:99999")
    assert p.returncode == 1
    assert p.stderr.startswith("error: cannot open a Zenoh router listening on tcp/127.0.0.1:99999")
    assert "Traceback" not in p.stderr and len(p.stderr.splitlines()) == 1
    p = _eamp("router", "--listen", "tcp/127.0.0.1:99999", EAMP_TRACEBACK="1")
    assert p.returncode == 1 and "Traceback" in p.stderr and "BusUnavailableError" in p.stderr


def _group(pgid: int) -> list[str]:
    got = subprocess.run(["pgrep", "-g", str(pgid)], capture_output=True, text=True)
    return got.stdout.split()


def test_sigterm_stops_a_command_and_the_processes_it_started() -> None:
    """SIGTERM is Ctrl-C for `eamp`: `bench strategy` stops the server it started (by
    default SIGTERM ended the bench at once and left its server running)."""
    with eamp_in_own_group("bench", "strategy", "--n", "1000000") as p:
        deadline = time.monotonic() + 90
        while len(_group(p.pid)) < 2:  # the bench and its server
            assert p.poll() is None and time.monotonic() < deadline, "no server started"
            time.sleep(0.2)
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
        left = _group(p.pid)
        if left:  # what the test catches is not left running
            os.killpg(p.pid, signal.SIGKILL)
        assert not left, f"processes left behind: {left}"
        assert p.returncode != 0


def test_a_fork_pool_of_workers_still_ends_on_its_terminate(tmp_path: Path) -> None:
    """`dataset build` ends its worker pool with Pool.terminate(), which is SIGTERM: a forked
    worker must die of it, not raise the parent's Ctrl-C inside multiprocessing and hang."""
    p = _eamp(
        "dataset", "build", "--out", str(tmp_path / "d"), "--n-train", "4",
        "--n-heldout", "0", "--workers", "2", timeout_s=240,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert "KeyboardInterrupt" not in p.stderr
    assert (tmp_path / "d" / "dataset_card.json").is_file()


@pytest.mark.parametrize("path", [Path("/proc/no-such-dir/x.png")])
def test_an_out_that_cannot_be_created_is_one_line(path: Path) -> None:
    p = _eamp("scenario", "show", "logistics-easy", "--out", str(path))
    assert p.returncode == 1 and p.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "Traceback" not in p.stderr


def _service(service: str, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """``python -m services.NAME`` with ``env`` as its only EAMP_ variables (and no scouting)."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith("EAMP_")}
    return subprocess.run(
        [sys.executable, "-m", f"services.{service}", *args],
        capture_output=True,
        text=True,
        env={**clean, "EAMP_ZENOH__MULTICAST": "false", **env},
        timeout=180,
    )


def _check(service: str, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    return _service(service, *args, "--check", **env)


def test_check_fails_on_what_the_service_would_fail_on_at_start(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.pt"
    trigger = _check("trigger", "--checkpoint", str(missing))
    assert trigger.returncode == 2 and str(missing) in trigger.stderr, trigger.stderr[-2000:]
    assert not trigger.stdout
    strategy = _check("strategy", "--checkpoint", str(missing))
    assert strategy.returncode == 2, strategy.stderr[-2000:]
    assert "backend 'compact' not loaded" in strategy.stderr and str(missing) in strategy.stderr
    world = _check("world", "--scenario", str(tmp_path / "no-such.yaml"))
    assert world.returncode == 2 and "no-such.yaml" in world.stderr, world.stderr[-2000:]
    bad = tmp_path / "controller.toml"
    bad.write_text("[templates.cruise]\nspeed_scale = 'fast'\n")
    controller = _check("controller", "--templates", str(bad))
    assert controller.returncode == 2 and "controller.toml" in controller.stderr, controller.stderr
    corrupt = tmp_path / "gate.pt"
    corrupt.write_bytes(b"not a torch file")
    for service in ("trigger", "strategy"):  # a file torch cannot read: one line, status 2
        got = _check(service, "--checkpoint", str(corrupt))
        assert got.returncode == 2, got.stderr[-2000:]
        assert f"{corrupt}: not a readable torch checkpoint" in got.stderr
        assert "Traceback" not in got.stderr and len(got.stderr.splitlines()) <= 2


def test_check_fails_on_a_misspelt_setting() -> None:
    """At start a variable of the service's prefix that is no setting is only warned about;
    the check is for finding it: an error, once, and no warning that it was ignored."""
    got = _check("world", EAMP_WORLD_SCENARO="logistics-hard")
    assert got.returncode == 2 and not got.stdout
    assert "error: EAMP_WORLD_SCENARO is not a WorldSettings setting" in got.stderr
    assert "did you mean EAMP_WORLD_SCENARIO?" in got.stderr
    for service, var in [
        ("world", "EAMP_WORLD_SCENARO"),
        ("trigger", "EAMP_TRIGGER_POLCY"),
        ("strategy", "EAMP_STRATEGY_BACKND"),
        ("controller", "EAMP_CONTROLLER_SOLVR"),
    ]:
        got = _check(service, **{var: "x"})
        assert got.returncode == 2, (service, got.stderr[-2000:])
        named = [line for line in got.stderr.splitlines() if var in line]
        assert len(named) == 1 and named[0].startswith("error: "), (service, got.stderr)


def test_check_names_a_misspelt_setting_before_what_fails_to_load() -> None:
    """The typo is often why the load fails: the check names it first, and loads nothing."""
    got = _check("world", EAMP_WORLD_SCENARIO="nosuch", EAMP_WORLD_SEEED="3")
    assert got.returncode == 2
    assert "EAMP_WORLD_SEEED is not a WorldSettings setting" in got.stderr
    assert "did you mean EAMP_WORLD_SEED?" in got.stderr


def test_a_setting_whose_json_does_not_parse_is_one_line_without_its_value() -> None:
    for args in ([], ["--check"]):
        bad = {"EAMP_TRIGGER_OPENAI_EXTRA_BODY": '{"api_key": "sk-secret", '}
        got = _service("trigger", *args, **bad)
        assert got.returncode == 2 and "Traceback" not in got.stderr, got.stderr[-2000:]
        assert "EAMP_TRIGGER_OPENAI_EXTRA_BODY" in got.stderr and "not valid JSON" in got.stderr
        assert "sk-secret" not in got.stderr + got.stdout


def test_a_service_that_cannot_reach_a_router_exits_2_in_one_line() -> None:
    """As docs/protocol.md says (EAMP_ZENOH__JOIN_TIMEOUT_S): a script can tell it apart."""
    nobody = f"tcp/127.0.0.1:{free_port()}"
    got = _service("world", EAMP_ZENOH__CONNECT=nobody, EAMP_ZENOH__JOIN_TIMEOUT_S="0.5")
    assert got.returncode == 2, got.stderr[-2000:]
    assert "cannot join the Zenoh bus" in got.stderr and "Traceback" not in got.stderr


def test_check_prints_the_settings_with_secrets_hidden() -> None:
    import json

    secrets = {
        "EAMP_API_TOKEN": "tok-123",
        "EAMP_STRATEGY_TEACHER__API_KEY": "key-456",
        "EAMP_STRATEGY_TEACHER__EXTRA_BODY": '{"api_key": "key-789", "top_k": 1}',
    }
    out = _check("strategy", **secrets)
    assert out.returncode == 0, out.stderr[-2000:]
    for secret in ("tok-123", "key-456", "key-789"):
        assert secret not in out.stdout + out.stderr
    got = json.loads(out.stdout)
    assert got["service"] == "strategy" and got["settings"]["api_token"] == "***"
    assert got["settings"]["teacher"]["extra_body"] == {"api_key": "***", "top_k": 1}
    trigger = json.loads(_check("trigger").stdout)  # an unset key is shown as unset
    assert trigger["settings"]["openai_api_key"] == ""
    assert [b["name"] for b in got["backends"] if b["loaded"]] == ["compact"]


@pytest.mark.parametrize("workers", [1, 2])
def test_an_interrupted_dataset_build_says_how_to_go_on(workers: int, tmp_path: Path) -> None:
    """Ctrl-C on a build (a terminal's: the whole group, its pool too): exit 130, the way to
    continue named and nothing else said, and --resume completes it."""
    out = tmp_path / "d"
    args = ["dataset", "build", "--out", str(out)]
    args += ["--n-train", "12", "--n-heldout", "0", "--workers", str(workers)]
    with eamp_in_own_group(*args) as p:
        deadline = time.monotonic() + 120
        manifest = out / "manifest.jsonl"  # a sample written: something to keep
        while not (manifest.is_file() and manifest.read_text().strip()):
            assert p.poll() is None and time.monotonic() < deadline, "no sample was written"
            time.sleep(0.05)
        os.killpg(p.pid, signal.SIGINT)
        err = p.communicate(timeout=60)[1]
    assert p.returncode == 130, err[-2000:]
    text = " ".join(err.split())
    assert f"the samples in {out} are kept" in text and "--resume" in text
    assert "Process ForkPoolWorker" not in err and "Traceback" not in err, err[-2000:]
    if workers > 1:
        return  # (the resume is the same)
    done = _eamp(*args, "--resume", timeout_s=240)
    assert done.returncode == 0, done.stderr[-2000:]
    card = json.loads((out / "dataset_card.json").read_text())
    assert card["splits"]["train"]["samples"] == 12  # the kept ones and the rest, once each


@pytest.mark.parametrize(
    "command",
    [
        ["bench", "exp1"],
        ["dataset", "outcomes"],
        ["dataset", "reverify"],
        ["train", "student", "--kind", "compact", "--out", "{tmp}/s.pt"],
    ],
)
def test_a_dataset_command_on_no_dataset_ends_in_one_error_line(
    command: list[str], tmp_path: Path
) -> None:
    """What is missing, in one plain line a script can grep (no markup, not wrapped)."""
    data = tmp_path / "no dataset [here]"  # markup-like and with spaces: printed as it is
    data.mkdir()
    p = _eamp(*[a.format(tmp=tmp_path) for a in command], "--data", str(data))
    assert p.returncode == 2, p.stderr
    (line,) = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert str(data) in line and ("manifest" in line or "build_config" in line), p.stderr
    assert "Traceback" not in p.stderr
