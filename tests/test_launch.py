"""`eamp up` and the service runtime: processes start, announce themselves, stop on signals."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import subprocess
import sys
import uuid

import pytest

from shared.bus import Bus
from shared.settings import ZenohSettings
from tests.conftest import free_port


async def _alive(bus: Bus, name: str, present: bool, timeout_s: float) -> bool:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while loop.time() < deadline:
        if (name in await bus.alive_services(0.5)) == present:
            return True
        await asyncio.sleep(0.2)
    return False


async def test_service_stops_cleanly_on_sigterm(bus, zenoh_env) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "tests.shared.echo_peer"], env=zenoh_env)
    try:
        assert await _alive(bus, "echo", True, 20.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        assert await _alive(bus, "echo", False, 10.0)
    finally:
        proc.kill()


async def test_eamp_up_starts_router_and_services_and_stops_on_ctrl_c_with_130() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ns = f"eamp/up-{uuid.uuid4().hex[:6]}"
    env = {"EAMP_ZENOH__NAMESPACE": ns}
    import os

    proc = subprocess.Popen(
        [sys.executable, "-m", "eamp", "up", "--endpoint", endpoint, "-s", "controller"],
        env={**os.environ, **env},
    )
    try:
        settings = ZenohSettings(connect=[endpoint], namespace=ns)
        bus = Bus(settings)
        # deadlines, not timings: generous so that a loaded machine does not fail the test
        await bus.open(timeout_s=90.0)
        try:
            assert await _alive(bus, "controller", True, 120.0)
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=30) == 130  # the episode did not finish
        finally:
            await bus.close()
    finally:
        proc.kill()
        proc.wait()


def test_eamp_up_waits_for_its_services_and_ends_well_with_the_episode() -> None:
    """The world's first tick waits for the controller started beside it, and the world
    ending its one episode ends ``eamp up`` with exit code 0 (not as a crash)."""
    import os

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {
        **os.environ,
        "EAMP_ZENOH__NAMESPACE": f"eamp/up-{uuid.uuid4().hex[:6]}",
        "EAMP_WORLD_EPISODE_TIME_LIMIT_S": "1.0",
        "EAMP_WORLD_LINGER_S": "0",
    }
    env.pop("EAMP_WORLD_WAIT_FOR", None)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "eamp",
            "up",
            "--endpoint",
            endpoint,
            "-s",
            "world",
            "-s",
            "controller",
            "--scenario",
            "highway-brake",
            "--seed",
            "3",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "the world finished its episode" in out.stderr
    assert "start timeout" not in out.stderr
    start = next(
        ln for ln in out.stderr.splitlines() if '"episode start"' in ln and "eamp.world" in ln
    )
    assert '"scenario": "highway-brake"' in start and '"seed": 3' in start


def test_eamp_up_world_alone_waits_for_a_controller_and_fails_without_one() -> None:
    """``eamp up -s world`` (you bring the controller) still makes the world wait for one; when
    none comes the world aborts with status 3 and ``eamp up`` reports a failure."""
    import os

    env = {
        **os.environ,
        "EAMP_ZENOH__NAMESPACE": f"eamp/up-{uuid.uuid4().hex[:6]}",
        "EAMP_WORLD_START_TIMEOUT_S": "2",
    }
    env.pop("EAMP_WORLD_WAIT_FOR", None)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = subprocess.run(
        [sys.executable, "-m", "eamp", "up", "--endpoint", endpoint, "-s", "world"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1, out.stderr[-2000:]
    assert "world exited with code 3" in out.stderr and "start timeout" in out.stderr


def test_eamp_up_external_service_is_waited_for_and_not_started() -> None:
    """``--external trigger``: ours is not started, and the world waits for yours (here none
    comes, so the world's start timeout names it)."""
    import os

    env = {
        **os.environ,
        "EAMP_ZENOH__NAMESPACE": f"eamp/up-{uuid.uuid4().hex[:6]}",
        "EAMP_WORLD_START_TIMEOUT_S": "2",
    }
    env.pop("EAMP_WORLD_WAIT_FOR", None)
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def up_until_the_start_timeout(*args: str) -> tuple[str, set[str]]:
        """``eamp up -s world ARGS``: its stderr and whom the world still waited for at its
        start timeout (the services it was told to wait for that had not come)."""
        cmd = [sys.executable, "-m", "eamp", "up", "--endpoint", endpoint, "-s", "world", *args]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 1, out.stderr[-2000:]
        line = next(ln for ln in out.stderr.splitlines() if '"msg": "start timeout"' in ln)
        return out.stderr, set(json.loads(line)["waiting_for"])

    err, waiting = up_until_the_start_timeout(
        "-s", "controller", "--external", "trigger", "--scenario", "highway-brake"
    )
    assert "router, world, controller running" in err
    # yours never comes; ours may or may not have come within the 2 s
    assert "trigger" in waiting and waiting <= {"controller", "trigger"}
    # a waiting list of yours (a JSON list too) replaces ours; --external adds to it. Nothing
    # is started beside the world, so it still waits for all it was told at the timeout: not
    # for ours (the controller), for yours and the external one
    env["EAMP_WORLD_WAIT_FOR"] = '["trigger"]'
    _, waiting = up_until_the_start_timeout("--external", "strategy")
    assert waiting == {"strategy", "trigger"}


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (["--external", "world"], "the world is the one that waits"),
        (["--external", "planner"], "unknown service 'planner'"),
        (["-s", "trigger", "--external", "trigger"], "also given with --service"),
        (["--scenario", "no-such-scenario"], "unknown scenario 'no-such-scenario'"),
    ],
)
def test_eamp_up_refuses_what_cannot_run(args: list[str], said: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "eamp", "up", "--no-router", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and said in " ".join(out.stderr.split()), out.stderr


def test_eamp_up_rejects_unknown_service() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "eamp", "up", "-s", "planner", "--no-router"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0
    assert "unknown service" in out.stderr and "controller" in out.stderr


async def test_liveliness_means_listening(bus, zenoh_env) -> None:
    """A peer that publishes as soon as the token appears is heard, however late main
    subscribed."""
    from shared import messages as m
    from tests.shared.samples import ego

    out = bus.subscribe(f"{bus.keys.ns}/out", m.EgoState)
    proc = subprocess.Popen([sys.executable, "-m", "tests.shared.slow_start_peer"], env=zenoh_env)
    try:
        assert await _alive(bus, "slow", True, 30.0)
        bus.publish(f"{bus.keys.ns}/in", ego(tick=1))
        assert (await out.get(timeout_s=10.0)).tick == 1
    finally:
        proc.kill()
        proc.wait()


async def test_a_held_token_appears_once_the_service_has_loaded(bus, zenoh_env) -> None:
    """The strategy service holds its token while its backends load (bus.hold_alive): a peer
    that starts on the token is answered by a loaded service."""
    from shared import messages as m
    from tests.shared.samples import ego

    out = bus.subscribe(f"{bus.keys.ns}/out", m.EgoState)
    cmd = [sys.executable, "-m", "tests.shared.slow_start_peer", "--hold"]
    proc = subprocess.Popen(cmd, env=zenoh_env)
    try:
        assert await _alive(bus, "slow", True, 30.0)
        bus.publish(f"{bus.keys.ns}/in", ego(tick=1))
        echo = await out.get(timeout_s=10.0)
        assert echo.tick == 1 and echo.speed_mps == 1.0, "the token came before the load"
    finally:
        proc.kill()
        proc.wait()


def test_a_child_imports_the_code_its_parent_runs(monkeypatch) -> None:
    # -P leaves the working directory out: a checkout run in place (or one on PYTHONPATH
    # beside an installed copy) still gives its children its own packages
    import os

    from eamp import launch

    root = str(launch.PACKAGE_ROOT)
    env = launch.child_env({"PYTHONPATH": "/elsewhere", "X": "1"})
    assert env["PYTHONPATH"].split(os.pathsep) == [root, "/elsewhere"] and env["X"] == "1"
    assert launch.child_env({"PYTHONPATH": root}) == {"PYTHONPATH": root}
    monkeypatch.setattr(launch, "PACKAGE_ROOT", launch.Path(launch.sysconfig.get_path("purelib")))
    assert launch.child_env({}) == {}  # an installed package: the child finds it anyway
    out = subprocess.run(
        [*launch.module_command("json.tool", "--help")], capture_output=True, text=True
    )
    assert out.returncode == 0 and launch.module_command("m")[1:3] == ["-P", "-m"]


def test_eamp_up_on_a_port_in_use_says_so_and_starts_nothing() -> None:
    """A second ``eamp up`` on the first one's port would join that stack's router: it is
    refused, naming the way out, before any process starts."""
    import os
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        out = subprocess.run(
            [sys.executable, "-m", "eamp", "up", "--endpoint", endpoint, "-s", "controller"],
            env=dict(os.environ),
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert out.returncode == 2, out.stderr[-2000:]
    err = " ".join(out.stderr.split())
    assert f"something already listens on {endpoint}" in err and "--no-router" in err
    assert "running" not in err  # nothing was started


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG")
def test_a_killed_eamp_up_takes_its_processes_with_it() -> None:
    """SIGKILL (an OOM kill, a terminal closed hard) leaves no router or service behind to
    hold the port."""
    import os
    import time
    from pathlib import Path

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "EAMP_ZENOH__NAMESPACE": f"eamp/up-{uuid.uuid4().hex[:6]}"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "eamp", "up", "--endpoint", endpoint, "-s", "controller"],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    kids: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while len(kids) < 2 and time.monotonic() < deadline:  # the router and the controller
            ps = subprocess.run(
                ["ps", "-o", "pid=", "--ppid", str(proc.pid)], capture_output=True, text=True
            )
            kids = {int(x) for x in ps.stdout.split()}
            time.sleep(0.2)
        assert len(kids) >= 2, "eamp up did not start its processes"
        proc.kill()
        proc.wait(30)
        deadline = time.monotonic() + 30

        def alive() -> set[int]:
            out = set()
            for k in kids:
                try:
                    stat = Path(f"/proc/{k}/stat").read_text()
                except OSError:
                    continue
                if stat.rsplit(")", 1)[1].split()[0] != "Z":
                    out.add(k)
            return out

        while alive() and time.monotonic() < deadline:
            time.sleep(0.2)
        left = alive()
    finally:
        for k in kids:
            with contextlib.suppress(OSError):
                os.kill(k, signal.SIGKILL)
    assert not left, f"still running after eamp up was killed: {left}"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_listener_is_told_apart_without_the_ipv6_table(monkeypatch, tmp_path) -> None:
    """Whose listener a port has: this process's own, nobody's for a port it does not
    listen on, and that also where IPv6 is disabled at boot (no /proc/net/tcp6), not
    "cannot tell", which would take another process's listener for the router's."""
    import os
    import socket

    from eamp import launch

    with socket.socket() as s:
        s.bind(("127.0.0.1", free_port()))
        s.listen()
        port = s.getsockname()[1]
        assert launch.listens_on(os.getpid(), port) is True
        assert launch.listens_on(os.getpid(), free_port()) is False
        monkeypatch.setattr(launch, "PROC_NET_TCP", ("/proc/net/tcp", str(tmp_path / "tcp6")))
        assert launch.listens_on(os.getpid(), port) is True
        monkeypatch.setattr(launch, "PROC_NET_TCP", (str(tmp_path / "tcp"),))
        assert launch.listens_on(os.getpid(), port) is None  # (no table: cannot tell)
