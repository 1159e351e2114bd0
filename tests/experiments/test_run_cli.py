"""``eamp run`` end to end as a user runs it: separate processes, JSON out, trace, plots.

Lockstep determinism is checked the way the issue states it: the same command twice gives
identical metrics (and the same trajectory, tick by tick).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from eamp.experiments.episode import deterministic_metrics
from eamp.experiments.trace import load_trace
from eamp.provenance import controller_fingerprint, numeric_platform
from services.strategy.config import LatencyProfile
from services.world.metrics import path_length, speed_std

pytestmark = pytest.mark.timeout(300)
KEYS = {"success", "collision", "timeout", "min_ttc", "ftime", "tlen", "svar", "triggers"}


def eamp_run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "eamp", "run", *args],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=240,
    )


@pytest.mark.slow
def test_same_command_twice_gives_identical_metrics(model_env, tmp_path: Path) -> None:
    # PCS triggers at t=0 and the student answers at ~2 s: the decision path is exercised
    base = ["--scenario", "logistics-medium", "--method", "pcs", "--seed", "3"]
    base += ["--time-limit-s", "6", "--json"]
    runs = []
    for i, extra in enumerate((["--plots"], ["--no-plots"])):
        p = eamp_run([*base, *extra, "--out", str(tmp_path / f"run{i}")], model_env)
        assert p.returncode == 0, p.stderr[-3000:]
        out = json.loads(p.stdout)  # one JSON object, nothing else on stdout
        assert KEYS | {"strategies"} <= set(out)
        runs.append(out)
    a, b = runs
    assert deterministic_metrics(a) == deterministic_metrics(b)
    assert a["strategies"], "no strategy decision: the decision path was not exercised"
    ta, tb = (load_trace(Path(r["trace"])) for r in runs)
    assert [t["ego"] for t in ta.ticks] == [t["ego"] for t in tb.ticks]
    assert [t["strategy"] for t in ta.ticks] == [t["strategy"] for t in tb.ticks]
    assert len(ta.ticks) == a["ticks"] and ta.decisions and ta.triggers
    # the ticks' ego states and the final one in the status: the states the metrics are of
    final = ta.status["ego"]
    assert final["tick"] == ta.status["tick"] == ta.ticks[-1]["tick"] + 1
    egos = [g for _, g in ta.ego_path()]  # what the plots draw
    assert len(egos) == len(ta.ticks) + 1 and egos[-1] == final
    tlen = path_length([e["x_m"] for e in egos], [e["y_m"] for e in egos])
    assert tlen == pytest.approx(ta.status["metrics"]["tlen_m"], rel=1e-12)
    svar = speed_std([e["speed_mps"] for e in egos])
    assert svar == pytest.approx(ta.status["metrics"]["svar_mps"], rel=1e-12)
    for name in ("bev.png", "speed.png", "metrics.json", "trace.jsonl"):
        assert (tmp_path / "run0" / name).stat().st_size > 0
    assert not (tmp_path / "run1" / "bev.png").exists()
    prov = json.loads((tmp_path / "run0" / "metrics.json").read_text())["provenance"]
    assert Path(prov["scenario_source"]).name == f"{a['scenario']}.toml"
    assert prov["code_version"] and set(prov["models"]) == {"gate", "student"}
    assert prov["backends"] == {"trigger": "compact", "strategy": "compact"}
    assert prov["controller_config"] == controller_fingerprint()
    assert prov["platform"] == numeric_platform()  # where the floats were rounded
    # the same command into run0 without plots: the earlier run's plots do not stay beside it
    p = eamp_run([*base, "--no-plots", "--out", str(tmp_path / "run0")], model_env)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "held an earlier run" in p.stderr
    assert deterministic_metrics(json.loads(p.stdout)) == deterministic_metrics(a)
    assert not (tmp_path / "run0" / "bev.png").exists()
    assert not (tmp_path / "run0" / "speed.png").exists()


def test_a_method_whose_model_is_missing_fails_clearly(tmp_path: Path) -> None:
    env = {"EAMP_STRATEGY_CHECKPOINT_PATH": str(tmp_path / "missing-student.pt")}
    p = eamp_run(["--scenario", "logistics-easy", "--method", "ocp"], env)
    assert p.returncode == 2
    assert "needs a model that is not shipped" in p.stderr and "missing-student.pt" in p.stderr
    p = eamp_run(["--scenario", "no-such-scenario", "--method", "rda"], {})
    assert p.returncode == 2 and "no-such-scenario" in p.stderr
    for limit in ("-5", "inf"):  # refused before the stack starts
        p = eamp_run(
            ["--scenario", "logistics-easy", "--method", "rda", "--time-limit-s", limit], {}
        )
        assert p.returncode == 2 and "--time-limit-s must be finite and > 0" in p.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\n[map]\nkind = "urban"\n[ego]\ngoal_lane = 4\n')
    p = eamp_run(["--scenario", str(bad), "--method", "rda"], {})
    assert p.returncode == 2 and str(bad) in p.stderr and "ego.goal_lane 4" in p.stderr
    assert "Traceback" not in p.stderr
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    p = eamp_run(["--scenario", "logistics-easy", "--method", "rda", "--out", str(a_file)], {})
    assert p.returncode == 2 and "exists and is not a folder" in p.stderr
    p = eamp_run(["--scenario", "logistics-easy", "--method", "rda", "--seed", "-1"], {})
    assert p.returncode == 2 and "--seed" in p.stderr
    # the runner sets the world's mode: one in the environment is not silently replaced
    p = eamp_run(
        ["--scenario", "logistics-easy", "--method", "rda"], {"EAMP_WORLD_MODE": "realtime"}
    )
    assert p.returncode == 2 and "EAMP_WORLD_MODE=realtime in the environment" in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.slow
@pytest.mark.parametrize(("stdin", "fmt"), [("pipe", "yaml"), ("file", "yaml"), ("pipe", "toml")])
def test_a_scenario_on_stdin_runs_and_is_kept_beside_the_metrics(
    stdin: str, fmt: str, tmp_path: Path
) -> None:
    """The world reads the scenario itself, and has neither a pipe nor our stdin; the copy
    it reads is named for what the text is (TOML on a pipe too)."""
    text = (
        "name: piped\nmap: {kind: urban, length_m: 60}\nego: {route_length_m: 40}\n"
        if fmt == "yaml"
        else 'name = "piped"\n[map]\nkind = "urban"\nlength_m = 60\n[ego]\nroute_length_m = 40\n'
    )
    src = tmp_path / "given.yaml"
    src.write_text(text)
    out = tmp_path / "out"
    args = ["--scenario", "/dev/stdin", "--method", "rda", "--time-limit-s", "2", "--no-plots"]
    with src.open() as f:
        p = subprocess.run(
            [sys.executable, "-m", "eamp", "run", *args, "--json", "--out", str(out)],
            **({"input": text} if stdin == "pipe" else {"stdin": f}),
            capture_output=True,
            text=True,
            timeout=240,
        )
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(p.stdout)["scenario"] == "piped"
    kept = out / f"piped.{fmt}"
    assert kept.read_text() == text
    prov = json.loads((out / "metrics.json").read_text())["provenance"]
    assert prov["scenario_source"] == "/dev/stdin" and prov["scenario_copy"] == str(kept)


def _children(pid: int) -> set[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return {int(x) for x in out.stdout.split()}


def _alive(pids: set[int]) -> set[int]:
    return {p for p in pids if Path(f"/proc/{p}").exists() and "Z" not in _state(p)}


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_no_process_outlives_eamp_run(sig: str, tmp_path: Path) -> None:
    """Ctrl-C stops the stack cleanly; a crash (SIGKILL) takes every child with it."""
    import signal
    import time

    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "eamp",
            "run",
            "--scenario",
            "logistics-hard",
            "--method",
            "rda",
            "--no-plots",
            "--out",
            str(tmp_path),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    kids: set[int] = set()
    while len(kids) < 5 and time.monotonic() < deadline:  # router, 3 services, world
        kids = _children(p.pid)
        time.sleep(0.2)
    assert len(kids) >= 5, "the stack did not come up"
    p.send_signal(getattr(signal, sig))
    p.wait(60)
    deadline = time.monotonic() + 60
    while _alive(kids) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = {}
    for pid in _alive(kids):  # report them, and do not leave them to the next test
        with contextlib.suppress(OSError):
            left[pid] = Path(f"/proc/{pid}/cmdline").read_bytes()
            os.kill(pid, signal.SIGKILL)
    assert not left, f"still running after {sig}: {left}"
    if sig == "SIGINT":
        assert p.returncode == 130 and "every process of the stack was stopped" in p.stderr.read()


@pytest.mark.slow
def test_a_lora_student_answers_on_the_bus(
    model_env, tiny_qwen_dir, tiny_qwen_lora_dir, tmp_path
) -> None:
    """`eamp run` with the environment's hf-lora student: every decision was asked of it
    (the tiny adapter knows another prompt, so an answer may be refused and the current
    strategy kept, saying why), and the run records which adapter it was."""
    from shared.vlm.qwen import adapter_digest

    env = {
        **model_env,
        "EAMP_STRATEGY_BACKEND": "hf-lora",
        "EAMP_STRATEGY_MODEL_PATH": str(tiny_qwen_dir),
        "EAMP_STRATEGY_ADAPTER_PATH": str(tiny_qwen_lora_dir),
        "EAMP_STRATEGY_MAX_NEW_TOKENS": "4",
    }
    args = ["--scenario", "logistics-medium", "--method", "pcs", "--seed", "3"]
    args += ["--time-limit-s", "6", "--no-plots", "--json", "--out", str(tmp_path)]
    p = eamp_run(args, env)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    decisions = load_trace(Path(out["trace"])).decisions
    assert decisions, "no decision: the strategy path was not exercised"
    model = f"{tiny_qwen_dir.name}+{tiny_qwen_lora_dir.name}@{adapter_digest(tiny_qwen_lora_dir)}"
    for d in decisions:
        assert (d["backend"], d["model"]) == ("hf-lora", model) or (
            d["backend"] == "keep" and "hf-lora answer rejected" in d["fallback"]
        ), d
    prov = json.loads((tmp_path / "metrics.json").read_text())["provenance"]
    assert prov["backends"]["strategy"] == "hf-lora"
    assert prov["models"]["student_adapter"] == adapter_digest(tiny_qwen_lora_dir)
    assert prov["models"]["student_vlm"]


@pytest.mark.slow
def test_realtime_uses_the_measured_latencies_unless_told_otherwise(model_env, tmp_path) -> None:
    """In realtime a decision takes effect when the model answers (DESIGN, Time); the
    paper's fixed latencies are the lockstep default only."""
    base = ["--scenario", "logistics-easy", "--method", "pcs", "--mode", "realtime"]
    base += ["--time-limit-s", "6", "--no-plots", "--json", "--out", str(tmp_path)]
    p = eamp_run(base, model_env)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    assert out["mode"] == "realtime" and out["latency_profile"] == "measured"
    decisions = load_trace(Path(out["trace"])).decisions
    assert decisions, "no decision: the strategy path was not exercised"
    # the model's own time, whatever it is on this machine: not the paper's fixed one
    paper = LatencyProfile()
    assert all(
        d["latency_ms"] > 0.0 and d["latency_ms"] not in (paper.student_ms, paper.teacher_ms)
        for d in decisions
    ), [d["latency_ms"] for d in decisions]


@pytest.mark.slow
def test_an_episode_that_was_not_exact_lockstep_says_so(model_env, tmp_path) -> None:
    """The controller is told to wait for a participant that never acks, for 0.1 s: every
    tick goes on without it. The episode still ends, and the metrics, the trace and the
    terminal say that it is not one to expect again."""
    env = {
        **model_env,
        "EAMP_CONTROLLER_UPSTREAM": "trigger,strategy,nobody",
        "EAMP_CONTROLLER_LOCKSTEP_WAIT_S": "0.1",
    }
    args = ["--scenario", "logistics-easy", "--method", "rda", "--time-limit-s", "1.5"]
    p = eamp_run([*args, "--no-plots", "--json", "--out", str(tmp_path)], env)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    assert out["state"] == "timeout" and out["watchdog_stops"] == 0
    assert out["lockstep_gaps"] == out["ticks"] > 0  # every tick
    assert out["reason"].endswith(f"; lockstep gaps={out['ticks']}")
    ticks = load_trace(Path(out["trace"])).ticks
    # (on a busy machine a real upstream may be named too, after 0.1 s)
    assert all("ack:nobody" in t["cmd"]["lockstep_gaps"] for t in ticks if t["cmd"])
    warning = " ".join(p.stderr.split())
    assert f"this episode solved {out['ticks']} lockstep tick(s) without all" in warning


@pytest.mark.parametrize("how", ["ctrl-c twice", "world killed"])
def test_an_interrupted_or_failed_run_keeps_its_trace_so_far(how: str, tmp_path: Path) -> None:
    """Ctrl-C (twice, as on a run that seems stuck) or a world that dies: what the episode
    did until then is on disk to look at, marked partial, and the next run clears it."""
    import signal
    import time

    out = tmp_path / "run"
    args = [sys.executable, "-m", "eamp", "run", "--scenario", "logistics-hard"]
    args += ["--method", "rda", "--no-plots", "--out", str(out)]
    p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        log = out / "logs" / "world.log"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and p.poll() is None:
            if log.is_file() and '"episode start"' in log.read_text(errors="replace"):
                break
            time.sleep(0.2)
        time.sleep(3.0)  # some ticks (the whole episode takes far longer)
        assert p.poll() is None, p.stderr.read()[-3000:]
        if how == "ctrl-c twice":
            p.send_signal(signal.SIGINT)
            time.sleep(0.02)
            p.send_signal(signal.SIGINT)
        else:
            (world,) = [
                k
                for k in _children(p.pid)
                if b"services.world" in Path(f"/proc/{k}/cmdline").read_bytes()
            ]
            os.kill(world, signal.SIGKILL)
        err = p.communicate(timeout=60)[1]
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == (130 if how == "ctrl-c twice" else 1), err[-3000:]
    partial = out / "trace.partial.jsonl"
    assert f"no final status): {partial}" in " ".join(err.split()), err[-3000:]
    tr = load_trace(partial)
    assert tr.meta["partial"] == ("interrupted" if how == "ctrl-c twice" else "failed")
    assert tr.meta["method"] == "rda" and tr.ticks and tr.status is None
    assert not (out / "metrics.json").exists() and not (out / "trace.jsonl").exists()
    assert [t["tick"] for t in tr.ticks] == list(range(len(tr.ticks)))
    assert not list(out.glob("*.tmp"))
    from eamp.experiments.outdir import clear_earlier_run

    assert clear_earlier_run(out, used_before=True) and not partial.exists()


def test_signals_held_while_the_stack_stops_are_raised_after() -> None:
    """A Ctrl-C during the shutdown and the writing of the files waits for them, then
    interrupts as it would have (SIGTERM as _Terminated), and the handlers come back."""
    import signal

    from eamp.experiments.run import _HeldSignals, _Terminated

    before = signal.getsignal(signal.SIGINT)
    held = _HeldSignals()
    held.hold()
    os.kill(os.getpid(), signal.SIGINT)
    os.kill(os.getpid(), signal.SIGTERM)
    held.release()
    assert held.got == [signal.SIGINT, signal.SIGTERM]
    assert signal.getsignal(signal.SIGINT) is before
    with pytest.raises(KeyboardInterrupt) as exc:
        held.raise_held()
    assert not isinstance(exc.value, _Terminated)
    held = _HeldSignals()
    held.hold()
    os.kill(os.getpid(), signal.SIGTERM)
    held.release()
    with pytest.raises(_Terminated):
        held.raise_held()
    _HeldSignals().raise_held()  # nothing held: nothing raised


def test_an_interrupt_after_the_final_status_keeps_the_whole_episode() -> None:
    """Once the final status is in, the runner still asks which services are alive (up to
    0.5 s): a Ctrl-C or SIGTERM there is after a complete episode, which gets its full
    files; before the status, or any other error, is a partial run."""
    from eamp.experiments.run import _interrupted_after_the_end, _Terminated

    whole = {"episode": ("result", "trace")}
    assert _interrupted_after_the_end(KeyboardInterrupt(), whole)
    assert _interrupted_after_the_end(_Terminated(), whole)
    assert not _interrupted_after_the_end(KeyboardInterrupt(), {})
    assert not _interrupted_after_the_end(RuntimeError("a bug"), whole)
