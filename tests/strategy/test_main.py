"""``python -m services.strategy`` as a real process: --help, and HTTP + Zenoh in one loop."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import tempfile
import time

import httpx

from shared.messages import StrategyDecision, StrategyQuery
from tests.conftest import free_port
from tests.strategy.test_node import ego, frame


def _fail(proc: subprocess.Popen, what: str) -> None:
    """Fail naming ``what`` and the process's last output, killed first so it ends."""
    proc.kill()
    rc = proc.wait()
    raise AssertionError(f"{what} (exit code {rc}): {_output(proc)[-2000:]}")


def _output(proc: subprocess.Popen) -> str:
    """All the process wrote so far (to a file, not a pipe: a full pipe would block it)."""
    log = proc.log  # type: ignore[attr-defined]
    log.seek(0)
    return log.read().decode(errors="replace")


def _check_up(proc: subprocess.Popen, deadline: float, what: str) -> None:
    """The process must stay up, and ``what`` come before ``deadline``."""
    if proc.poll() is not None:
        _fail(proc, f"the process ended before {what}")
    if time.monotonic() > deadline:
        _fail(proc, f"not within the deadline: {what}")


async def _wait_ready(proc: subprocess.Popen, port: int) -> None:
    """Until the process answers /readyz with 200 (it must stay up meanwhile)."""
    deadline = time.monotonic() + 60
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=5) as c:
        while True:
            try:
                if (await c.get("/readyz")).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            _check_up(proc, deadline, "/readyz answered 200")
            await asyncio.sleep(0.1)


async def _wait_alive(proc: subprocess.Popen, bus, name: str) -> None:
    """Until ``name``'s liveliness token is seen on ``bus`` (it may come after /readyz)."""
    deadline = time.monotonic() + 60
    while name not in await bus.alive_services(0.5):
        _check_up(proc, deadline, f"{name}'s token seen")
        await asyncio.sleep(0.1)


def _stop(proc: subprocess.Popen) -> int:
    """SIGTERM, then the exit code (killed after 20 s)."""
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def test_help():
    r = subprocess.run(
        [sys.executable, "-m", "services.strategy", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "--backend" in r.stdout and "--no-bus" in r.stdout


def _start(port: int, env: dict) -> subprocess.Popen:
    """``python -m services.strategy`` on ``port``, its output captured in ``proc.log``."""
    log = tempfile.TemporaryFile()  # noqa: SIM115 (it lives as long as the process)
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.strategy", "--port", str(port)],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    proc.log = log  # type: ignore[attr-defined]
    return proc


async def test_process_serves_rest_and_the_bus(zenoh_env, bus, student_ckpt):
    port = free_port()
    env = dict(zenoh_env, EAMP_STRATEGY_CHECKPOINT_PATH=str(student_ckpt))
    proc = _start(port, env)
    try:
        await _wait_ready(proc, port)
        await _wait_alive(proc, bus, "strategy")
        q = StrategyQuery(sim_time_s=1.0, image=frame(1), ego=ego(1))
        d = await bus.query(bus.keys.strategy_query, q, StrategyDecision, timeout_s=10)
        assert d.backend == "compact" and d.model.startswith("test-student@")
    finally:
        rc = _stop(proc)
    assert rc == 0, _output(proc)[-2000:]


async def test_a_run_that_needs_its_backend_ends_when_it_cannot_load(zenoh_env, bus, tmp_path):
    """With EAMP_STRATEGY_REQUIRE_READY (the experiment runner sets it) a student that cannot
    load ends the service, by name, before it announces itself; without it, it stays up."""
    env = dict(zenoh_env, EAMP_STRATEGY_CHECKPOINT_PATH=str(tmp_path / "none.pt"))
    proc = _start(free_port(), {**env, "EAMP_STRATEGY_REQUIRE_READY": "true"})
    seen = set()
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None:  # watched while it starts: it never announces itself
            seen |= await bus.alive_services(0.2)
            assert time.monotonic() < deadline
        rc = proc.wait()
    finally:
        proc.kill()
    err = _output(proc)
    assert rc == 3, err[-2000:]
    assert "error: backend 'compact' not loaded" in err and "none.pt" in err
    assert "Traceback" not in err
    assert "strategy" not in seen
    port = free_port()
    proc = _start(port, env)
    try:
        await _wait_alive(proc, bus, "strategy")
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=5) as c:
            assert (await c.get("/readyz")).status_code == 503
    finally:
        _stop(proc)


def test_bad_configuration_is_a_clean_error():
    r = subprocess.run(
        [sys.executable, "-m", "services.strategy", "--no-bus", "--backend", "oracle"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "unknown backend 'oracle'; known: compact, hf-lora, teacher" in r.stderr
    assert "Traceback" not in r.stderr


async def test_bus_setting_from_the_environment_is_honoured(student_ckpt):
    """EAMP_STRATEGY_BUS=false serves REST alone: no router is needed (with the bus the
    process would fail to join one and exit)."""
    port, nobody = free_port(), free_port()
    env = dict(
        os.environ,
        EAMP_STRATEGY_BUS="false",
        EAMP_STRATEGY_CHECKPOINT_PATH=str(student_ckpt),
        EAMP_ZENOH__CONNECT=f'["tcp/127.0.0.1:{nobody}"]',
    )
    proc = _start(port, env)
    try:
        await _wait_ready(proc, port)
    finally:
        rc = _stop(proc)
    assert rc == 0, _output(proc)[-2000:]


def test_busy_port_is_a_clean_error():
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(
            [sys.executable, "-m", "services.strategy", "--no-bus", "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in r.stderr and "EAMP_STRATEGY_PORT" in r.stderr
