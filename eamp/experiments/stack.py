"""One namespaced EAMP stack as separate processes: router, trigger, strategy, controller.

The three long-lived services stay up across episodes (they reset their per-episode state
when a new ``episode_id`` appears). The world is one process per episode (``eamp run``: the
plain ``python -m services.world`` any replacement can copy), or, with ``world_server``
(``eamp bench``), one long-lived world that runs each episode on request
(``EAMP_WORLD_SERVE``, services/world/server.py), so a hundred episodes in a row do not pay a
hundred process start-ups. Every child is started with ``PR_SET_PDEATHSIG`` (Linux),
so it is killed if this process dies, even by SIGKILL, and :meth:`Stack.close` stops
everything (SIGTERM, then SIGKILL) on normal exit, Ctrl-C or an exception.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import IO

from eamp.experiments.methods import Method, check_latency_profile, service_env
from eamp.launch import (
    child_env,
    dies_with_me,
    module_command,
    stack_env,
    stop_all,
    wait_listening,
)
from shared.bus import Bus, QueryError
from shared.messages import EpisodeRequest, EpisodeStatus

LONG_LIVED = ("trigger", "strategy", "controller")


def check_world_mode(mode: str, env: Mapping[str, str] | None = None) -> None:
    """The runner sets the world's mode: one the environment names otherwise would be
    silently replaced, so it is refused (ValueError), as a trigger policy is."""
    env = os.environ if env is None else env
    given = env.get("EAMP_WORLD_MODE", "").strip().lower()
    if given and given != mode:
        raise ValueError(
            f"EAMP_WORLD_MODE={given} in the environment, but this run is {mode}: the runner "
            "sets the world's mode (eamp run --mode; the bench runs lockstep), so unset it"
        )


OLD_WORLD_GRACE_S = 15.0  # a finished episode's world that is still up after this is killed


def camera_mode(method: Method, asked: str | None = None) -> str:
    """The world's camera mode for ``method``: frames on request (the gate's clip ticks, the
    student's tick; the same frames as streaming at a fraction of the rendering), none for
    a method nobody reads frames for. ``asked`` (the user's EAMP_WORLD_CAMERA) may choose
    ``stream`` or ``query``; a method that reads frames never runs with the camera off."""
    from services.world.settings import camera_alias

    a = str(camera_alias((asked or "").strip().lower()))
    if a == "off" or not a:
        return "query" if method.needs_camera else "off"
    return a  # stream, query, or a typo the world refuses naming EAMP_WORLD_CAMERA


class StackError(RuntimeError):
    """A process of the stack could not start or died; the message names it and its log."""


ERROR_CONTINUATION_LINES = 4  # a pydantic error: its model, the field, the message


def last_error_line(log: Path, max_chars: int = 400) -> str:
    """What went wrong, from a service's log: its last ``error: ...`` line (as a bad setting
    is reported) with the lines that continue it (a validation error names the field on
    the next ones), joined by " | "; else the last line of a traceback; "" when neither."""
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    for i in range(len(lines) - 1, -1, -1):
        ln = lines[i]
        if ln.lower().startswith("error:"):
            more = []
            for nxt in lines[i + 1 : i + 1 + ERROR_CONTINUATION_LINES]:
                if nxt.startswith(("{", "Traceback")) or nxt.lower().startswith("error:"):
                    break  # a log record (JSON lines) or another report: not this one's
                more.append(nxt)
            return " | ".join([ln, *more])[:max_chars]
        if ln.split(":")[0].endswith(("Error", "Exception")):
            return ln[:max_chars]
    return ""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux only)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, sig)


def spawn(
    args: list[str], env: Mapping[str, str], log_path: Path | None
) -> subprocess.Popen[bytes]:
    """Start ``args`` with ``env``; output goes to ``log_path`` (appended) or is discarded."""
    out: IO[bytes] | int = subprocess.DEVNULL
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        out = open(log_path, "ab")  # noqa: SIM115 (closed right after Popen; the child keeps it)
    try:
        return subprocess.Popen(
            args,
            env=child_env(env),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            preexec_fn=dies_with_me(),
        )
    finally:
        if not isinstance(out, int):
            out.close()


def wait_for_port(port: int, timeout_s: float, proc: subprocess.Popen[bytes]) -> None:
    """Until the router ``proc`` listens on the loopback ``port``, or a StackError why not."""
    if not wait_listening(("127.0.0.1", port), proc, timeout_s=timeout_s):
        if proc.poll() is not None:
            raise StackError(f"the Zenoh router exited with code {proc.returncode}")
        raise StackError(f"the Zenoh router did not listen on port {port} within {timeout_s:.0f} s")


class Router:
    """A Zenoh router process on a free loopback port (``eamp router``)."""

    #: Ports tried: the free port found is free only until the router binds it, and another
    #: process (a parallel run, any outgoing connection) may take it in between.
    ATTEMPTS = 3

    def __init__(self, log_dir: Path | None = None, timeout_s: float = 30.0) -> None:
        log = None if log_dir is None else log_dir / "router.log"
        for attempt in range(1, self.ATTEMPTS + 1):
            port = free_port()
            self.endpoint = f"tcp/127.0.0.1:{port}"
            self.proc = spawn(
                module_command("eamp", "router", "--listen", self.endpoint), os.environ, log
            )
            try:
                wait_for_port(port, timeout_s, self.proc)
                return
            except StackError as exc:
                exited = self.proc.poll() is not None
                self.close()
                if exited and attempt < self.ATTEMPTS:
                    continue  # (most likely its port was taken since free_port: another one)
                raise StackError(f"{exc} (its output: {log})" if log else str(exc)) from None
            except BaseException:
                self.close()
                raise

    def close(self) -> None:
        stop_all({"router": self.proc}, timeout_s=3.0)

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Stack:
    """Trigger, strategy and controller of one method in namespace ``namespace``.

    ``extra_env`` is applied to every service (after the method's settings, so a user can
    still override any ``EAMP_*`` variable, e.g. a checkpoint path). ``world_server``: the
    world runs as a fourth long-lived service that takes episodes on request
    (:meth:`request_episode`) instead of one process per episode (:meth:`start_world`).
    """

    def __init__(
        self,
        endpoint: str,
        method: Method,
        latency_profile: str = "paper",
        namespace: str | None = None,
        log_dir: Path | None = None,
        extra_env: Mapping[str, str] | None = None,
        world_server: bool = False,
    ) -> None:
        self.endpoint = endpoint
        self.world_server = world_server
        self.namespace = namespace or f"eamp/x-{uuid.uuid4().hex[:10]}"
        self.log_dir = log_dir
        self.extra_env = dict(extra_env or {})
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.world: subprocess.Popen[bytes] | None = None
        # worlds of earlier episodes still lingering (they exit on their own, see start_world)
        self._old_worlds: list[tuple[subprocess.Popen[bytes], float]] = []
        self.method = method
        self.latency_profile = check_latency_profile(latency_profile)  # as results record it
        self._env = self._envs(method, latency_profile)

    # --- environment ----------------------------------------------------------------------
    def _envs(self, method: Method, latency_profile: str) -> dict[str, dict[str, str]]:
        base = stack_env(self.endpoint, self.namespace)
        out = {}
        for svc, extra in service_env(method, latency_profile).items():
            env = dict(base)
            env.update(extra)
            env.update(self.extra_env)
            out[svc] = env
        return out

    def env(self, service: str) -> dict[str, str]:
        if service == "world":
            env = stack_env(self.endpoint, self.namespace)
            env.update(self.extra_env)
            return env
        return dict(self._env[service])

    @property
    def services(self) -> tuple[str, ...]:
        """The long-lived services of this stack (the world too when it serves episodes)."""
        return (*LONG_LIVED, "world") if self.world_server else LONG_LIVED

    def _log(self, name: str) -> Path | None:
        return None if self.log_dir is None else self.log_dir / f"{name}.log"

    # --- processes ------------------------------------------------------------------------
    def start(self, services: tuple[str, ...] | None = None) -> None:
        for svc in self.services if services is None else services:
            self.start_service(svc)

    def start_service(self, svc: str) -> None:
        old = self.procs.get(svc)
        if old is not None and old.poll() is None:
            return
        env = self.env(svc)
        if svc == "world":  # only a serving world is long-lived
            env.update({"EAMP_WORLD_SERVE": "true", "EAMP_WORLD_LINGER_S": "0.3"})
        self.procs[svc] = spawn(module_command(f"services.{svc}"), env, self._log(svc))

    def stop_service(self, svc: str, timeout_s: float = 8.0) -> None:
        p = self.procs.pop(svc, None)
        if p is not None:
            stop_all({svc: p}, timeout_s)

    def kill_service(self, svc: str) -> None:
        """SIGKILL one service (fault-injection tests)."""
        p = self.procs.get(svc)
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()

    def set_method(self, method: Method, latency_profile: str | None = None) -> list[str]:
        """Reconfigure for ``method``; restarts only the services whose settings change."""
        lp = check_latency_profile(latency_profile or self.latency_profile)
        new = self._envs(method, lp)
        changed = [s for s in LONG_LIVED if new[s] != self._env[s]]
        self.method, self.latency_profile, self._env = method, lp, new
        for svc in changed:
            if svc in self.procs:
                self.stop_service(svc)
                self.start_service(svc)
        return changed

    def dead(self) -> dict[str, int]:
        """Long-lived services that have exited, with their exit codes."""
        return {s: p.returncode for s, p in self.procs.items() if p.poll() is not None}

    def check_alive(self) -> None:
        dead = self.dead()
        if dead:
            svc, code = next(iter(dead.items()))
            raise StackError(f"the {svc} service exited with code {code}{self.why(svc)}")

    def why(self, name: str) -> str:
        """``: <its last error line>; see <its log>`` for a process that died (or "")."""
        path = self._log(name)
        if path is None:
            return ""
        reason = last_error_line(path)
        return (f": {reason}" if reason else "") + f"; see {path}"

    def episode_request(
        self,
        scenario: str,
        seed: int,
        episode_id: str,
        mode: str = "lockstep",
        time_limit_s: float | None = None,
        wait_for: tuple[str, ...] = LONG_LIVED,
    ) -> EpisodeRequest:
        """One episode's world settings, for a world process of its own (:meth:`start_world`)
        or for the serving world (:meth:`request_episode`): the same either way."""
        return EpisodeRequest(
            sim_time_s=0.0,
            scenario=scenario,
            seed=seed,
            episode_id=episode_id,
            mode=mode,
            time_limit_s=time_limit_s,
            camera=camera_mode(self.method, self.env("world").get("EAMP_WORLD_CAMERA")),
            wait_for=list(wait_for),
        )

    def start_world(
        self, req: EpisodeRequest, extra_env: Mapping[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        """A world process that runs ``req`` and exits."""
        env = self.env("world")
        env.update(
            {
                "EAMP_WORLD_SCENARIO": req.scenario,
                "EAMP_WORLD_SEED": str(req.seed),
                "EAMP_WORLD_MODE": req.mode,
                "EAMP_WORLD_EPISODE_ID": req.episode_id,
                "EAMP_WORLD_LINGER_S": "0.3",
                "EAMP_WORLD_SERVE": "false",  # this one runs the episode above, then exits
            }
        )
        if req.wait_for is not None:  # None: the world's own setting, as a serving world does
            env["EAMP_WORLD_WAIT_FOR"] = ",".join(req.wait_for)
        if req.camera is not None:
            env["EAMP_WORLD_CAMERA"] = req.camera
        if req.time_limit_s is not None:
            env["EAMP_WORLD_EPISODE_TIME_LIMIT_S"] = repr(float(req.time_limit_s))
        env.update(extra_env or {})
        self._retire_world()
        self.world = spawn(module_command("services.world"), env, self._log("world"))
        return self.world

    async def request_episode(
        self, bus: Bus, req: EpisodeRequest, timeout_s: float = 30.0
    ) -> EpisodeStatus:
        """Ask the serving world (``world_server``) to run ``req``; returns its ``accepted``
        status."""
        try:
            return await bus.query(bus.keys.episode_query, req, EpisodeStatus, timeout_s)
        except QueryError as exc:
            where = f" (log: {self._log('world')})" if self.log_dir is not None else ""
            msg = f"the world did not take episode {req.episode_id}: {exc}{where}"
            raise StackError(msg) from exc

    def _retire_world(self, grace_s: float = OLD_WORLD_GRACE_S) -> None:
        """Let the previous episode's world finish its linger (publishing nothing more)
        while the next one starts, instead of waiting for it: the wait left a core idle
        between episodes. One still up ``grace_s`` after it was retired is killed."""
        now = time.monotonic()
        if self.world is not None:
            self._old_worlds.append((self.world, now))
            self.world = None
        keep = []
        for proc, since in self._old_worlds:
            if proc.poll() is not None:
                continue
            if now - since > grace_s:
                proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(1.0)
                continue
            keep.append((proc, since))
        self._old_worlds = keep

    def close(self, timeout_s: float = 8.0) -> None:
        procs = dict(self.procs)
        if self.world is not None:
            procs["world"] = self.world
        for i, (proc, _) in enumerate(self._old_worlds):
            procs[f"world-{i}"] = proc
        stop_all(procs, timeout_s)
        self.procs.clear()
        self._old_worlds.clear()

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
