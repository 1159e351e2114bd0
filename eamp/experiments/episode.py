"""Run one episode on a running :class:`~eamp.experiments.stack.Stack` and record its trace.

The runner is a passive listener on the bus (never a lockstep participant): it subscribes to
every topic before the world starts, starts the world process (or, with a serving world,
asks it for the episode), waits for the world's final
``EpisodeStatus`` (watching that the processes stay alive and a wall-clock limit), then waits
briefly for the last in-flight messages and returns the metrics with the :class:`Trace`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict

from eamp.experiments.stack import LONG_LIVED, Stack, StackError
from eamp.experiments.trace import Trace
from shared.bus import Bus
from shared.messages import (
    GAP_GATE_ERROR,
    GAP_POLICY_ERROR,
    ControlCommand,
    EgoState,
    EpisodeMetrics,
    EpisodeStatus,
    ObjectList,
    Route,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)
from shared.runtime import TICK_FAILED

BIG = 1 << 20  # queue depth of the recorder's subscriptions: it never drops a tick


class EpisodeResult(BaseModel):
    """One finished episode: what ran, how it ended, its metrics."""

    model_config = ConfigDict(extra="forbid")

    scenario: str
    seed: int
    method: str
    latency_profile: str
    mode: str
    episode_id: str
    state: str
    reason: str
    metrics: EpisodeMetrics
    ticks: int
    wall_s: float
    trace: str | None = None

    def summary(self) -> dict[str, Any]:
        """The ``eamp run --json`` object (metric names as in the paper's tables)."""
        m = self.metrics
        return {
            "scenario": self.scenario,
            "method": self.method,
            "seed": self.seed,
            "mode": self.mode,
            "latency_profile": self.latency_profile,
            "state": self.state,
            "reason": self.reason,
            "success": m.success,
            "collision": m.collision,
            "timeout": m.timeout,
            "min_ttc": m.min_ttc_s,
            "ftime": m.ftime_s,
            "tlen": m.tlen_m,
            "svar": m.svar_mps,
            "triggers": m.triggers,
            "strategies": m.strategies,
            "min_distance": m.min_distance_m,
            "trigger_delays": m.trigger_delays_s,
            "false_triggers_per_min": m.false_triggers_per_min,
            "watchdog_stops": m.watchdog_stops,
            "road_departures": m.road_departures,
            "lockstep_gaps": m.lockstep_gaps,
            "lockstep_gap_kinds": m.lockstep_gap_kinds,
            "fallbacks": m.fallbacks,
            "ticks": self.ticks,
            "wall_s": round(self.wall_s, 2),
            "trace": self.trace,
        }


def deterministic_metrics(summary: dict[str, Any]) -> dict[str, Any]:
    """The part of a summary that must repeat exactly in lockstep (drops wall time, paths)."""
    dropped = ("wall_s", "trace", "out", "plots", "plot_error")
    return {k: v for k, v in summary.items() if k not in dropped}


def gap_warning(
    ticks: int, episodes: int | None = None, kinds: Mapping[str, int] | None = None
) -> str:
    """Why a result with lockstep gaps is not to be trusted to repeat (``episodes``: how
    many of a bench run's; None: the one episode of ``eamp run``; ``kinds``: ticks per gap
    name, which are then listed)."""
    what = "this episode" if episodes is None else f"{episodes} episode(s)"
    named = f" ({', '.join(f'{k} on {n}' for k, n in sorted(kinds.items()))})" if kinds else ""
    return (
        f"{what} solved {ticks} lockstep tick(s) without all of their inputs{named} (a "
        "service's wait ran out or a service was gone; the controller log names them): the "
        "same seed may give other metrics"
    )


def evaluation_errors(kinds: Mapping[str, int]) -> dict[str, int]:
    """The gap kinds that say a service's tick failed (``trigger:policy-error``: the
    trigger's policy raised; ``trigger:gate-error``: its model gave no answer;
    ``trigger:error``, ``strategy:error``: anything else in their tick raised), with their
    ticks: those ticks did not run as the method is configured, so the episode is no result
    of it (a bug or a broken service, not a slow machine)."""
    return {k: n for k, n in kinds.items() if k.rsplit(":", 1)[-1].endswith("error")}


#: the gap of a tick whose gate gave no answer (timeout, connection refused...): no traceback
GATE_ERROR = f"trigger:{GAP_GATE_ERROR}"
#: the gap of a tick whose trigger policy raised (its traceback is in the trigger's log)
POLICY_ERROR = f"trigger:{GAP_POLICY_ERROR}"


def evaluation_error_message(errors: Mapping[str, int], log_dir: str) -> str:
    """One line naming each service whose tick failed and where its log says why."""
    parts = []
    for kind, n in sorted(errors.items()):
        svc = kind.split(":", 1)[0]
        where = (
            f"the gate gave no answer; {log_dir}/{svc}.log says why"
            if kind == GATE_ERROR
            else f"traceback in {log_dir}/{svc}.log"
        )
        parts.append(f"{kind} on {n} tick(s) ({where})")
    return (
        "a service's tick failed: " + "; ".join(parts) + ". Those ticks did not run as the "
        "method is configured, so the episode is not a result of the method"
    )


def tick_failures(log_dir: Path) -> dict[str, int]:
    """Per service, the log lines that say a tick's (or an edge's) work raised
    (``shared.runtime.log_tick_failure``): how a realtime run, which has no lockstep acks,
    learns that a service's tick raised. Lines that are not JSON are skipped."""
    counts: dict[str, int] = {}
    for path in sorted(log_dir.glob("*.log")):
        n = 0
        with path.open(encoding="utf-8", errors="replace") as lines:
            for line in lines:
                if f'"{TICK_FAILED}"' not in line:
                    continue
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                n += isinstance(rec, dict) and rec.get(TICK_FAILED) is True
        if n:
            counts[path.stem] = n
    return counts


class TraceRecorder:
    """Subscribes to every topic of a namespace and fills a :class:`Trace`."""

    def __init__(self, bus: Bus, episode_id: str, full: bool = True) -> None:
        self.bus = bus
        self.episode_id = episode_id
        self.trace = Trace()
        self.final: EpisodeStatus | None = None
        self._final_evt = asyncio.Event()
        self._changed = asyncio.Event()
        k = bus.keys
        t = self.trace
        feeds: list[tuple[str, type, Callable[[Any], None]]] = [
            (k.tick, WorldTick, lambda m: t.ticks.__setitem__(m.tick, m)),
            (k.ego, EgoState, lambda m: t.egos.__setitem__(m.tick, m)),
            (k.command, ControlCommand, lambda m: t.commands.__setitem__(m.tick, m)),
            (k.objects, ObjectList, lambda m: t.objects.__setitem__(m.tick, m)),
            (k.trigger, TriggerEvent, t.triggers.append),
            (k.decision, StrategyDecision, t.decisions.append),
            (k.route, Route, self._on_route),
            (k.episode, EpisodeStatus, self._on_status),
        ]
        if not full:  # metrics only: the world's final status carries them
            feeds = feeds[-1:]
        self.full = full
        self._subs = [bus.subscribe(key, model, "queue", BIG) for key, model, _ in feeds]
        self._tasks = [
            asyncio.create_task(self._pump(sub, sink))
            for sub, (_, _, sink) in zip(self._subs, feeds, strict=True)
        ]

    async def _pump(self, sub: Any, sink: Callable[[Any], None]) -> None:
        async for msg in sub:
            sink(msg)
            self._changed.set()

    def _on_route(self, r: Route) -> None:
        if self.trace.route is None:
            self.trace.route = r

    def _on_status(self, s: EpisodeStatus) -> None:
        if s.episode_id != self.episode_id:
            return
        if s.state != "running":
            self.final = s
            self.trace.status = s
            self._final_evt.set()

    async def wait_final(self, timeout_s: float) -> EpisodeStatus | None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._final_evt.wait(), timeout_s)
        return self.final

    async def settle(
        self, last_tick: int, timeout_s: float = 2.0, quiet_s: float | None = None
    ) -> None:
        """Wait until the commands up to ``last_tick`` are in (they are in flight).

        ``quiet_s`` (realtime): also stop once nothing has come for that long, since a tick
        the controller skipped (tick 0, a watchdog tick) never gets a command.
        """
        deadline = time.monotonic() + timeout_s
        t = self.trace
        while self.full and time.monotonic() < deadline:
            if all(k in t.commands and k in t.egos for k in range(last_tick + 1)):
                return
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), quiet_s or 0.1)
            except TimeoutError:
                if quiet_s is not None:
                    return

    async def close(self) -> None:
        """Stop and undeclare the subscriptions: a long-lived runner (a bench worker) would
        otherwise keep receiving, decoding and buffering every later episode's messages,
        and under load the router drops what a congested subscriber cannot take, the
        final status among them."""
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for sub in self._subs:
            self.bus.unsubscribe(sub)


async def wait_alive(
    bus: Bus, stack: Stack, services: tuple[str, ...] = LONG_LIVED, timeout_s: float = 180.0
) -> float:
    """Wait until ``services`` show their liveliness tokens; returns the wall seconds waited."""
    t0 = time.monotonic()
    want = set(services)
    while True:
        stack.check_alive()
        seen = await bus.alive_services(timeout_s=0.5)
        if want <= seen:
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout_s:
            raise StackError(
                f"services {sorted(want - seen)} did not come up within {timeout_s:.0f} s "
                f"(logs in {stack.log_dir})"
            )
        await asyncio.sleep(0.1)


#: wall seconds an episode may take before it counts as hung, at least
WALL_TIMEOUT_S = 900.0


def wall_limit_s(scenario: str, mode: str, time_limit_s: float | None = None) -> float:
    """A lockstep episode runs many times faster than sim time; a realtime one takes its
    whole sim time in wall time, so its limit grows with the scenario's time limit."""
    if mode != "realtime":
        return WALL_TIMEOUT_S
    if time_limit_s is None:
        from services.world.scenarios import ScenarioError, load_scenario

        try:
            time_limit_s = load_scenario(scenario).time_limit_s
        except (ScenarioError, OSError):  # the world says what is wrong with it
            return WALL_TIMEOUT_S
    return max(WALL_TIMEOUT_S, 1.5 * time_limit_s + 60.0)


def new_episode_id(scenario: str, seed: int, method: str) -> str:
    """Unique per run, so long-lived services reset even when the same seed repeats."""
    return f"{scenario}-s{seed}-{method}-{uuid.uuid4().hex[:8]}"


async def run_episode(
    stack: Stack,
    bus: Bus,
    scenario: str,
    seed: int,
    *,
    mode: str = "lockstep",
    time_limit_s: float | None = None,
    wall_timeout_s: float | None = None,
    world_env: dict[str, str] | None = None,
    during: Callable[[Trace], Any] | None = None,
    record: bool = True,
) -> tuple[EpisodeResult, Trace]:
    """Start the world for one episode, wait for its end, return (result, trace).

    ``during`` (tests: fault injection) is called about every 50 ms of wall time with the trace
    so far while the episode runs (``eamp run`` keeps it that way, to write it if the run
    fails). With ``record=False`` only the final status is heard
    (the trace is then empty apart from it): cheaper, for experiment episodes without figures.
    ``wall_timeout_s`` (default :func:`wall_limit_s`): a run that takes longer is stopped.
    """
    if stack.world_server and world_env:
        raise ValueError("world_env needs a world process per episode (Stack world_server off)")
    if stack.world_server and "world" not in stack.procs:
        raise StackError("the stack's serving world is not started (Stack.start)")
    episode_id = new_episode_id(scenario, seed, stack.method.name)
    rec = TraceRecorder(bus, episode_id, full=record)
    if wall_timeout_s is None:  # the world's own limit: the request's, else its setting's
        env_limit = (world_env or {}).get("EAMP_WORLD_EPISODE_TIME_LIMIT_S") or stack.env(
            "world"
        ).get("EAMP_WORLD_EPISODE_TIME_LIMIT_S")
        limit = time_limit_s
        if limit is None and env_limit:
            with contextlib.suppress(ValueError):
                limit = float(env_limit)
        wall_timeout_s = wall_limit_s(scenario, mode, limit)
    t0 = time.monotonic()
    try:
        await wait_alive(bus, stack, stack.services)
        req = stack.episode_request(scenario, seed, episode_id, mode, time_limit_s)
        if stack.world_server:
            await stack.request_episode(bus, req)
            world = stack.procs["world"]
        else:
            world = stack.start_world(req, extra_env=world_env)
        final = None
        while final is None:
            final = await rec.wait_final(0.05)
            if final is not None:
                break
            if during is not None:
                during(rec.trace)
            if world.poll() is not None:
                final = await rec.wait_final(1.0)  # the status may still be in flight
                if final is None:
                    raise StackError(
                        f"the world exited with code {world.returncode} before the episode "
                        f"ended{stack.why('world') or f' (log: {stack.log_dir})'}"
                    )
            if time.monotonic() - t0 > wall_timeout_s:
                raise StackError(f"episode {episode_id} did not end within {wall_timeout_s:.0f} s")
        await rec.settle(final.tick - 1, quiet_s=0.25 if mode == "realtime" else None)
        # the world lingers (EAMP_WORLD_LINGER_S), repeating only its final status, and exits
        # on its own, so the next episode need not wait for it (Stack reaps it)
    finally:
        await rec.close()
    wall = time.monotonic() - t0
    trace = rec.trace
    trace.meta = {
        "scenario": scenario,
        "seed": seed,
        "method": stack.method.name,
        "latency_profile": stack.latency_profile,
        "mode": mode,
        "episode_id": episode_id,
        "namespace": stack.namespace,
    }
    if final.metrics is None:  # aborted before it ran (a start timeout): nothing to measure
        raise StackError(f"episode {episode_id} ended without metrics: {final.reason}")
    result = EpisodeResult(
        scenario=final.scenario,
        seed=seed,
        method=stack.method.name,
        latency_profile=stack.latency_profile,
        mode=mode,
        episode_id=episode_id,
        state=final.state,
        reason=final.reason,
        metrics=final.metrics,
        ticks=final.tick,
        wall_s=wall,
    )
    return result, trace
