"""``eamp up`` and ``eamp router``: the stack as local processes, as docker-compose runs it."""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import os
import signal
import site
import socket
import subprocess
import sys
import sysconfig
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import typer

from shared.cli import check_seed

SERVICES = ("world", "trigger", "strategy", "controller")


# the directory this eamp (and its services and shared) was imported from
PACKAGE_ROOT = Path(__file__).resolve().parent.parent


def module_command(module: str, *args: str) -> list[str]:
    """``python -P -m module args``: ``-P`` keeps the working directory off the child's
    import path, so a user's own ``shared.py`` or ``services/`` there cannot shadow the
    package (a plug-in beside the user is still found: :func:`shared.plugins.load_plugins`
    looks there last). Start it with :func:`child_env`."""
    return [sys.executable, "-P", "-m", module, *args]


def child_env(env: Mapping[str, str]) -> dict[str, str]:
    """``env`` for a :func:`module_command` child: PYTHONPATH starts with the directory the
    parent's packages came from unless that is a site directory, so the child runs the same
    code (a checkout run in place, not another copy installed in the environment)."""
    root = str(PACKAGE_ROOT)
    sites = {*site.getsitepackages(), site.getusersitepackages(), sysconfig.get_path("purelib")}
    parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if root in sites or root in parts:
        return dict(env)
    return {**env, "PYTHONPATH": os.pathsep.join([root, *parts])}


def available_services() -> list[str]:
    """Services that have a runnable ``python -m services.NAME`` entry point."""
    return [s for s in SERVICES if importlib.util.find_spec(f"services.{s}.__main__") is not None]


def stack_env(endpoint: str, namespace: str | None = None) -> dict[str, str]:
    """Environment that points a service at the router on ``endpoint``."""
    env = dict(os.environ)
    env["EAMP_ZENOH__MODE"] = "client"
    env["EAMP_ZENOH__CONNECT"] = f'["{endpoint}"]'
    env["EAMP_ZENOH__MULTICAST"] = "false"
    env.setdefault("HF_HUB_OFFLINE", "1")
    if namespace:
        env["EAMP_ZENOH__NAMESPACE"] = namespace
    return env


def die_with(parent: int) -> Callable[[], None]:
    """preexec_fn: SIGKILL this child when ``parent`` dies (also if it already has).

    SIGKILL, not SIGTERM: the parent crashed, nobody reads a clean shutdown any more, and a
    Zenoh router can hang in ``close()`` after SIGTERM (observed), which would leave it behind.
    """

    def pre_exec() -> None:  # runs in the child between fork and exec
        with contextlib.suppress(Exception):
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died between fork and prctl
            os.kill(os.getpid(), signal.SIGKILL)

    return pre_exec


def dies_with_me() -> Callable[[], None] | None:
    """The ``preexec_fn`` of a child that must not outlive this process (Linux; elsewhere
    None: the orderly stop is all there is)."""
    return die_with(os.getpid()) if sys.platform.startswith("linux") else None


def start_router(endpoint: str, env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        module_command("eamp", "router", "--listen", endpoint),
        env=child_env(env),
        preexec_fn=dies_with_me(),
    )


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/HOST:PORT`` endpoint, else None."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def listening(address: tuple[str, int]) -> bool | None:
    """Whether something accepts connections at ``address`` now (every address the name
    resolves to, IPv6 too); None when the name does not resolve (the router will say so)."""
    try:
        with socket.create_connection(address, timeout=0.2):
            return True
    except socket.gaierror:
        return None
    except OSError:
        return False


#: Linux's tables of TCP sockets; the IPv6 one is absent where IPv6 is disabled at boot
PROC_NET_TCP = ("/proc/net/tcp", "/proc/net/tcp6")


def listens_on(pid: int, port: int) -> bool | None:
    """Whether process ``pid`` holds a TCP socket listening on ``port`` (Linux's /proc);
    None where that cannot be read."""
    tables = []
    try:
        for name in PROC_NET_TCP:
            with contextlib.suppress(FileNotFoundError):  # (one missing: the other tells)
                tables.append(Path(name).read_text())
        if not tables:
            return None
        sockets = {
            f"socket:[{fields[9]}]"
            for text in tables
            for fields in (line.split() for line in text.splitlines()[1:])
            if fields[3] == "0A" and int(fields[1].rsplit(":", 1)[1], 16) == port
        }
        fds = list(Path(f"/proc/{pid}/fd").iterdir())
    except (OSError, ValueError, IndexError):
        return None
    for fd in fds:
        with contextlib.suppress(OSError):  # (closed since it was listed)
            if os.readlink(fd) in sockets:
                return True
    return False


def wait_listening(
    address: tuple[str, int] | None,
    proc: subprocess.Popen[bytes],
    stopped: Callable[[], bool] = lambda: False,
    timeout_s: float = 20.0,
) -> bool:
    """Wait until the router started as ``proc`` listens (False: it exited, never did, or
    ``stopped``). Without an address to probe, half a second and whether it still runs.
    Something else listening there (it took the port first) is not the router: it is waited
    past, and the router, unable to bind, exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None and not stopped():
        up = None if address is None else listening(address)
        if up is None:  # (not tcp, or a name that does not resolve: the router tells)
            time.sleep(0.5)
            return proc.poll() is None
        if up and address is not None and listens_on(proc.pid, address[1]) is not False:
            return True
        time.sleep(0.05)
    return False


def stop_all(procs: dict[str, subprocess.Popen[bytes]], timeout_s: float = 8.0) -> None:
    """SIGTERM everything, then SIGKILL what is still there after ``timeout_s``."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in procs.values():
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def up(
    endpoint: str = typer.Option(
        "tcp/127.0.0.1:7447", help="Router endpoint: started there, or joined with --no-router."
    ),
    service: list[str] = typer.Option(
        None, "--service", "-s", help="Only these services (default: all that exist)."
    ),
    no_router: bool = typer.Option(
        False,
        "--no-router",
        help="Join an existing router at --endpoint instead of starting one there.",
    ),
    external: list[str] = typer.Option(
        None,
        "--external",
        "-x",
        help="A service you run yourself in place of ours (trigger, strategy, controller): "
        "the world waits for its liveliness token too before tick 0.",
    ),
    scenario: str | None = typer.Option(
        None, help="The world's scenario, a shipped name or a file (EAMP_WORLD_SCENARIO)."
    ),
    seed: int | None = typer.Option(
        None, callback=check_seed, help="The world's seed (EAMP_WORLD_SEED)."
    ),
) -> None:
    """Start the router and the services as local processes, until the episode ends.

    All stop when the world's episode ends (exit 0), when one of them exits (exit 1), or on
    Ctrl-C or SIGTERM (exit 130, as eamp run: the episode did not finish). The strategy's REST
    port is EAMP_STRATEGY_PORT (8000): a second stack beside this one needs another (0: any
    free)."""
    external = external or []
    names = service or [s for s in available_services() if s not in external]
    unknown = sorted(set(names) - set(SERVICES))
    if unknown:
        raise typer.BadParameter(f"unknown service(s) {unknown}; known: {list(SERVICES)}")
    _check_external(external, names)
    env = stack_env(endpoint)
    if scenario is not None:
        from services.world.scenarios import load_scenario

        load_scenario(scenario)  # a bad file fails here, naming the file and the field
        env["EAMP_WORLD_SCENARIO"] = scenario  # the world runs in this directory too
    if seed is not None:
        env["EAMP_WORLD_SEED"] = str(seed)
    # the world's first tick waits for a controller (its own or yours, which declares the
    # token 'controller'), for the other services started here, as docker-compose sets it,
    # and for the ones you run yourself
    waited = ["controller", *(n for n in names if n not in ("world", "controller"))]
    if "EAMP_WORLD_WAIT_FOR" in env:  # yours replaces ours (csv or a JSON list)
        from shared.settings import SettingsError, csv_list

        try:
            given = csv_list(env["EAMP_WORLD_WAIT_FOR"])
        except ValueError as exc:
            raise SettingsError(f"EAMP_WORLD_WAIT_FOR: {exc}") from None
        if not isinstance(given, list):
            raise SettingsError("EAMP_WORLD_WAIT_FOR: not a list of service names")
        waited = [str(w) for w in given]
    waited += [x for x in external if x not in waited]
    env["EAMP_WORLD_WAIT_FOR"] = ",".join(waited)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    stopping = interrupted = False
    ended: str | None = None  # the process whose exit ended the loop (None: a signal)

    def on_signal(*_: object) -> None:
        nonlocal stopping, interrupted
        stopping = interrupted = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    address = tcp_address(endpoint)
    if not no_router and address is not None and listening(address):
        # our services would join that one's router and stack: say so instead
        typer.echo(
            f"error: something already listens on {endpoint} (another eamp up or router?): "
            "join it with --no-router, or give another --endpoint",
            err=True,
        )
        raise typer.Exit(2)
    try:
        if not no_router:
            procs["router"] = start_router(endpoint, env)
            if not wait_listening(address, procs["router"], lambda: stopping) and not stopping:
                code = procs["router"].poll()
                why = "did not listen within 20 s" if code is None else f"exited with code {code}"
                typer.echo(f"eamp up: the router on {endpoint} {why}", err=True)
                raise typer.Exit(1)
        for name in names:
            if stopping:  # Ctrl-C while the router came up
                break
            # a killed eamp up (SIGKILL, a closed terminal) takes its processes with it
            procs[name] = subprocess.Popen(
                module_command(f"services.{name}"), env=child_env(env), preexec_fn=dies_with_me()
            )
        if not stopping:
            typer.echo(f"eamp up: {', '.join(procs)} running (Ctrl-C stops them)", err=True)
        code = 0
        while not stopping:
            for name, p in procs.items():
                if p.poll() is None:
                    continue
                stopping, ended = True, name
                if name == "world" and p.returncode == 0:
                    # the world runs one episode and exits: the stack's work is done
                    typer.echo("eamp up: the world finished its episode; stopping", err=True)
                else:
                    typer.echo(f"eamp up: {name} exited with code {p.returncode}", err=True)
                    code = 1
                break
            time.sleep(0.2)
    finally:
        stop_all(procs)
    if interrupted and ended is None:  # not after the episode had ended or a service failed
        typer.echo("eamp up: interrupted; every process was stopped", err=True)
        code = 130
    raise typer.Exit(code)


def _check_external(external: list[str], started: list[str]) -> None:
    for name in external:
        if name == "world":
            raise typer.BadParameter(
                "the world is the one that waits, so eamp up cannot wait for yours: start the "
                "rest with --service trigger --service strategy --service controller, and "
                "have your world wait for their liveliness tokens before its first tick "
                "(docs/replace-a-service.md, section 4)",
                param_hint="--external",
            )
        if name not in SERVICES:
            raise typer.BadParameter(
                f"unknown service {name!r}; known: {list(SERVICES[1:])}", param_hint="--external"
            )
        if name in started:
            raise typer.BadParameter(
                f"{name!r} is also given with --service: ours would run beside yours",
                param_hint="--external",
            )


def router(
    listen: list[str] = typer.Option(
        ["tcp/127.0.0.1:7447"], "--listen", "-l", help="Endpoints to listen on."
    ),
) -> None:
    """Run a Zenoh router (what the eclipse/zenoh container does under docker-compose)."""
    from shared.router import run_router

    run_router(listen)
