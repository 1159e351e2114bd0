"""``eamp run``: one episode of the whole stack over Zenoh, then metrics, trace and plots."""

from __future__ import annotations

import contextlib
import math
import re
import signal
import sys
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from eamp.experiments.methods import LATENCY_OPTION_HELP, METHODS
from shared.cli import check_seed
from shared.files import write_json

if TYPE_CHECKING:
    from eamp.experiments.trace import Trace


PARTIAL_TRACE = "trace.partial.jsonl"  # an interrupted or failed run's trace so far


class _HeldSignals:
    """Ctrl-C and SIGTERM wait while the stack stops and the run's files are written (each
    process gets SIGTERM, then SIGKILL after a deadline, so this ends): a second Ctrl-C must
    not cut either short. :meth:`release` puts the handlers back and says what came."""

    def __init__(self) -> None:
        self.got: list[int] = []
        self._old: dict[int, Any] = {}

    def hold(self) -> None:
        def note(signum: int, _frame: object) -> None:
            self.got.append(signum)

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old.setdefault(sig, signal.signal(sig, note))

    def release(self) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old.clear()

    def raise_held(self) -> None:
        """The first signal held, raised as it would have been (the run was interrupted)."""
        if self.got:
            raise _Terminated() if self.got[0] == signal.SIGTERM else KeyboardInterrupt()


class _Terminated(KeyboardInterrupt):
    """SIGTERM, turned into the same clean shutdown path as Ctrl-C."""


def _on_sigterm(*_: object) -> None:
    raise _Terminated()


def _on_sigint(*_: object) -> None:
    """Ctrl-C raised where it lands. asyncio.run's own handler cancels the episode task
    instead, and Python 3.11's wait_for can swallow that cancellation (the episode then runs
    on to its end and exits 0)."""
    raise KeyboardInterrupt()


def _read_if_special(scenario: str) -> str | None:
    """The text of a scenario given as a pipe or device (/dev/stdin, /proc/self/fd/N), else
    None: the world process reads the file again, and has neither our stdin nor the pipe."""
    p = Path(scenario)
    if not p.exists() or p.is_dir():
        return None
    if not p.is_file() or p.absolute().parts[1:2] in (("dev",), ("proc",)):
        return p.read_text()
    return None


def _safe_name(name: str) -> str:
    """``name`` if it can be a file or folder name, else ``scenario`` (no path escapes)."""
    return name if re.fullmatch(r"[\w][\w.-]*", name) else "scenario"


def check_out_dir(out: Path) -> None:
    """``--out`` is a folder, or nothing yet (a file there would end in a traceback)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")


def run_once(
    scenario: str,
    method_name: str,
    seed: int,
    *,
    mode: str = "lockstep",
    latency_profile: str | None = None,
    out: Path | None = None,
    time_limit_s: float | None = None,
    plots: bool = True,
    log: Any = None,
) -> dict[str, Any]:
    """Start router + stack, run one episode, stop everything; returns the summary dict.

    ``latency_profile`` None: ``paper`` in lockstep (the paper's fixed latencies), ``measured``
    in realtime, where a decision takes effect when the model has answered.
    Raises MissingModelError / UnknownMethodError / ScenarioError before starting anything.
    """
    from eamp.experiments.methods import (
        backend_notes,
        check_latency_profile,
        check_models,
        get_method,
    )
    from eamp.experiments.outdir import claimed, clear_earlier_run
    from eamp.experiments.stack import check_world_mode
    from services.world.scenarios import load_scenario, parse_scenario
    from services.world.sim import World

    say = log or (lambda msg: None)
    method = get_method(method_name)
    for note in backend_notes(method):
        say(note)
    if mode not in ("lockstep", "realtime"):
        raise ValueError(f"unknown mode {mode!r}; known: lockstep, realtime")
    check_world_mode(mode)
    if latency_profile is None:
        latency_profile = "paper" if mode == "lockstep" else "measured"
    latency_profile = check_latency_profile(latency_profile)
    piped = _read_if_special(scenario)
    sc = parse_scenario(piped, Path(scenario)) if piped is not None else load_scenario(scenario)
    World.from_scenario(sc, seed)  # a draw the simulator cannot build fails here, by name
    if time_limit_s is not None and not (time_limit_s > 0 and math.isfinite(time_limit_s)):
        raise ValueError(f"--time-limit-s must be finite and > 0 sim seconds, got {time_limit_s}")
    check_models(method)
    out = out or Path("runs") / f"{_safe_name(sc.name)}-{method.name}-s{seed}"
    check_out_dir(out)
    running = None if piped is not None else Path(scenario)  # (a piped one is copied anew)
    with claimed(out) as used_before:
        if clear_earlier_run(out, running, used_before):
            say(f"{out} held an earlier run: its metrics, trace, plots and logs were removed")
        return _run_in(
            out,
            sc,
            scenario,
            piped,
            method,
            seed,
            mode=mode,
            latency_profile=latency_profile,
            time_limit_s=time_limit_s,
            plots=plots,
            say=say,
        )


def _run_in(
    out: Path,
    sc: Any,
    scenario: str,
    piped: str | None,
    method: Any,
    seed: int,
    *,
    mode: str,
    latency_profile: str,
    time_limit_s: float | None,
    plots: bool,
    say: Any,
) -> dict[str, Any]:
    """The part of :func:`run_once` that writes into ``out`` (held by this process)."""
    import asyncio

    from eamp.experiments.episode import run_episode, wait_alive
    from eamp.experiments.stack import Router, Stack
    from eamp.provenance import (
        code_version,
        controller_fingerprint,
        model_fingerprint,
        numeric_platform,
    )
    from services.world.metrics import METRICS_VERSION
    from services.world.scenarios import scenario_digest, scenario_format
    from shared.bus import Bus
    from shared.settings import ZenohSettings

    kept: Path | None = None
    if piped is not None:  # kept beside the metrics: the world reads this copy
        # named as it was parsed (TOML if so named, or if it is TOML and not YAML); a file
        # without a name field is named by its stem, and an unsafe name is always written in it
        suffix = "." + scenario_format(piped, Path(scenario))
        kept = out / f"{_safe_name(sc.name)}{suffix}"
        kept.write_text(piped)
        scenario = str(kept)
    logs = out / "logs"
    t0 = time.monotonic()
    router = Router(logs)
    stack = Stack(router.endpoint, method, latency_profile, log_dir=logs)
    live: dict[str, Trace] = {}  # the trace while it is recorded: kept if the run fails
    ended: dict[str, Any] = {}  # (result, trace) once the world's final status came
    failure: BaseException | None = None
    held = _HeldSignals()
    try:
        stack.start()

        async def episode():
            zs = ZenohSettings(mode="client", connect=[router.endpoint], namespace=stack.namespace)
            async with Bus(zs, service="runner") as bus:
                up = await wait_alive(bus, stack)
                say(f"stack up in {time.monotonic() - t0:.1f} s ({up:.1f} s waiting)")
                got = await run_episode(
                    stack,
                    bus,
                    scenario,
                    seed,
                    mode=mode,
                    time_limit_s=time_limit_s,
                    during=lambda tr: live.setdefault("trace", tr),
                )
                ended["episode"] = got
                return got, await bus.alive_services(timeout_s=0.5)

        (result, trace), alive = asyncio.run(episode())
        died = _died(stack, alive)
    except BaseException as exc:  # (Ctrl-C, a StackError, or a bug: its trace helps too)
        if not _interrupted_after_the_end(exc, ended):
            failure = exc
            raise
        # the episode is whole: its files are written below, then the run stops as told
        # (which services died is not checked any more: null, not "none")
        (result, trace), died = ended["episode"], None
        held.got.append(signal.SIGTERM if isinstance(exc, _Terminated) else signal.SIGINT)
    finally:
        held.hold()  # a second Ctrl-C must cut short neither the shutdown nor the files
        try:
            stack.close()
            router.close()
            if failure is not None:
                # what a user stopped, or what ran out or crashed, is what they will look at
                meta = {
                    "scenario": scenario,
                    "seed": seed,
                    "method": method.name,
                    "latency_profile": latency_profile,
                    "mode": mode,
                }
                _keep_partial(live.get("trace"), failure, out, say, meta)
        finally:
            if failure is not None:  # (on its way out: a signal held now changes nothing)
                held.release()
    try:  # (still held: a Ctrl-C after the episode had ended gets its files, then 130)
        failed = _failed(trace, died, logs)
        trace_path = trace.write_jsonl(out / "trace.jsonl")
        result = result.model_copy(update={"trace": str(trace_path)})
        record = {
            **result.model_dump(mode="json"),
            **failed,  # in the file too: a script must not take a failed run as good
            # what produced it: the scenario file (a copy may keep a shipped scenario's
            # name), the code and the model files the method loaded
            "provenance": {
                "scenario_source": sc.source,
                "scenario_digest": scenario_digest(sc),
                "metrics_version": METRICS_VERSION,
                "scenario_copy": str(kept) if kept is not None else None,
                "code_version": code_version(),
                "models": model_fingerprint(),
                # which models answered: the method's unless the environment swapped them
                "backends": {
                    "trigger": method.trigger_backend,
                    "strategy": method.strategy_backend,
                },
                "controller_config": controller_fingerprint(),
                "platform": numeric_platform(),
            },
        }
        write_json(out / "metrics.json", record, indent=2)
    finally:
        held.release()
    if held.got:
        say(f"the episode had ended: its trace and metrics are in {out} (no figures)")
    held.raise_held()
    summary = {**result.summary(), **failed}
    if plots:
        summary["plots"], plot_error = write_plots(trace_path, out)
        if plot_error:
            summary["plot_error"] = plot_error
    summary["out"] = str(out)
    return summary


def write_plots(trace_path: Path, out: Path) -> tuple[list[str], str | None]:
    """bev.png and speed.png of a written trace: (the figures written, why the others were
    not). The metrics and trace are on disk by now, so a figure that fails is a warning: the
    episode's result and exit status stay what the episode earned."""
    from eamp.experiments.figure import why_not_drawn
    from eamp.experiments.plots import plot_bev, plot_speed
    from eamp.experiments.trace import load_trace

    written: list[str] = []
    try:
        tf = load_trace(trace_path)
        for plot, name in ((plot_bev, "bev.png"), (plot_speed, "speed.png")):
            written.append(str(plot(tf, out / name)))
    except Exception as exc:  # any drawing failure, reported in one line
        return written, why_not_drawn(exc)
    return written, None


def _interrupted_after_the_end(exc: BaseException, ended: dict[str, Any]) -> bool:
    """A Ctrl-C or SIGTERM that came once the final status was in (while the services'
    liveness was asked): the episode is complete, so it gets its full files, not a partial."""
    return isinstance(exc, KeyboardInterrupt) and "episode" in ended


def _keep_partial(
    partial: Trace | None, failure: BaseException, out: Path, say: Any, meta: dict[str, Any]
) -> None:
    """Write the trace so far of a run that was interrupted or failed after its first tick."""
    if partial is None or not partial.ticks:
        return
    why = "interrupted" if isinstance(failure, KeyboardInterrupt) else "failed"
    partial.meta = {**meta, "partial": why}
    with contextlib.suppress(OSError):
        p = partial.write_jsonl(out / PARTIAL_TRACE)
        say(f"the trace so far ({len(partial.ticks)} ticks, no final status): {p}")


def _failed(trace: Trace, died: dict[str, str] | None, logs: Path) -> dict[str, Any]:
    """What degraded the episode: from its trace, its services' logs and which died (None:
    not checked)."""
    from eamp.experiments.episode import tick_failures
    from services.trigger.engine import reports_policy_error

    # evaluations whose policy raised, as the trace's events say: in realtime no lockstep ack
    # carries the gap, so this is where a broken policy shows (in lockstep the gaps say it
    # too); and, per service, the ticks whose work raised, from its log
    return {
        "policy_errors": sum(reports_policy_error(e) for e in trace.triggers),
        # per reason, the evaluations whose gate answer was unusable and so raw 0
        "gate_errors": dict(
            sorted(Counter(e.gate_error for e in trace.triggers if e.gate_error).items())
        ),
        "tick_failures": tick_failures(logs),
        "services_died": died,
    }


def _died(stack: Any, alive: set[str], grace_s: float = 3.0) -> dict[str, str]:
    """The long-lived services that died during the episode (the bench keeps no such one):
    those that exited, and those whose token is gone and that exit within ``grace_s`` (one
    that raised may still be closing its session)."""
    import subprocess

    for svc in [s for s in stack.procs if s not in alive and s != "world"]:
        with contextlib.suppress(subprocess.TimeoutExpired):
            stack.procs[svc].wait(timeout=grace_s)
    return {
        svc: f"exited with code {code}{stack.why(svc)}"
        for svc, code in stack.dead().items()
        if svc != "world"
    }


def _table(summary: dict[str, Any]):
    from rich.table import Table

    t = Table(
        title=f"{summary['method'].upper()} on {summary['scenario']} (seed {summary['seed']}, "
        f"{summary['mode']})"
    )
    t.add_column("metric")
    t.add_column("value", justify="right")

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        return "-" if v is None else str(v)

    for key in (
        "state",
        "success",
        "collision",
        "timeout",
        "min_ttc",
        "ftime",
        "tlen",
        "svar",
        "triggers",
        "strategies",
        "watchdog_stops",
        "road_departures",
        "lockstep_gaps",
        "fallbacks",
        "ticks",
        "wall_s",
    ):
        t.add_row(key, fmt(summary[key]))
    return t


def run(
    scenario: str = typer.Option(..., help="scenario name (eamp scenario list) or file path"),
    method: str = typer.Option(
        "eamp", help=f"one of {', '.join(METHODS)}, or a method a plug-in registers (EAMP_PLUGINS)"
    ),
    seed: int = typer.Option(0, callback=check_seed, help="scenario seed"),
    mode: str = typer.Option("lockstep", help="lockstep (deterministic) | realtime"),
    latency_profile: str = typer.Option(
        None,
        help=LATENCY_OPTION_HELP + "; default: paper in lockstep, measured in realtime",
    ),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    out: Path = typer.Option(None, help="output dir (default runs/<scenario>-<method>-s<seed>)"),
    time_limit_s: float = typer.Option(None, help="override the scenario's time limit (sim s)"),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="write bev.png and speed.png"),
) -> None:
    """Run one episode of the whole stack over Zenoh (separate processes), print the metrics.

    Router, world, trigger, strategy and controller run in their own namespace on a free
    loopback port and are stopped at the end (also on Ctrl-C); trace and plots go to --out.
    """
    from rich.console import Console
    from rich.markup import escape

    from eamp.experiments.episode import (
        GATE_ERROR,
        POLICY_ERROR,
        evaluation_error_message,
        evaluation_errors,
        gap_warning,
    )
    from eamp.experiments.methods import MissingModelError, UnknownMethodError
    from eamp.experiments.stack import StackError
    from eamp.figures import json_line
    from services.trigger.backends.base import UNPARSEABLE
    from services.trigger.engine import is_gate_failure
    from services.world.scenarios import ScenarioError
    from shared.plugins import PluginError

    err = Console(stderr=True, soft_wrap=True)  # never cut a path in an error message
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    old_int = signal.signal(signal.SIGINT, _on_sigint)
    try:
        summary = run_once(
            scenario,
            method,
            seed,
            mode=mode,
            latency_profile=latency_profile,
            out=out,
            time_limit_s=time_limit_s,
            plots=plots,
            log=lambda m: err.print(f"[dim]{m}[/dim]"),
        )
    except (MissingModelError, UnknownMethodError, ScenarioError, PluginError, ValueError) as exc:
        err.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False)
        raise typer.Exit(2) from None
    except StackError as exc:
        err.print(f"[red]stack failed:[/red] {escape(str(exc))}", highlight=False)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        err.print("[yellow]interrupted: every process of the stack was stopped[/yellow]")
        raise typer.Exit(130) from None
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)
    kinds = summary.get("lockstep_gap_kinds") or {}
    errors = evaluation_errors(kinds)
    if summary["policy_errors"] and POLICY_ERROR not in errors:
        errors[POLICY_ERROR] = summary["policy_errors"]  # realtime: no acks say it
    gate = summary["gate_errors"]
    no_answer = sum(n for reason, n in gate.items() if is_gate_failure(reason))
    if no_answer and GATE_ERROR not in errors:
        errors[GATE_ERROR] = no_answer  # the same
    if gate.get(UNPARSEABLE):  # the model's own answers: the episode is still the method's
        err.print(
            f"[yellow]warning:[/yellow] the gate's answer was not in the format on "
            f"{gate[UNPARSEABLE]} evaluation(s), each counted as raw 0 "
            f"({escape(summary['out'])}/logs/trigger.log has them)"
        )
    for svc, n in summary["tick_failures"].items():  # the same: realtime has no acks
        errors.setdefault(f"{svc}:error", n)
    if summary["lockstep_gaps"] and not errors and not summary["services_died"]:
        why = gap_warning(summary["lockstep_gaps"], kinds=kinds)
        why += ". If no service was down or misconfigured, run it again on a quieter machine"
        err.print(f"[yellow]warning:[/yellow] {escape(why)}")
    if json_out:
        sys.stdout.write(json_line(summary))
    else:
        Console().print(_table(summary))
        typer.echo(f"trace: {summary['trace']}")
        for p in summary.get("plots") or []:
            typer.echo(f"plot:  {p}")
    if summary.get("plot_error"):
        err.print(
            f"[yellow]warning:[/yellow] figures not written ({escape(summary['plot_error'])}); "
            f"metrics and trace are in {escape(summary['out'])}",
            highlight=False,
        )
    for svc, why in summary["services_died"].items():  # printed last, where it is seen
        err.print(
            f"[red]error:[/red] the {svc} service {escape(why)}, during the episode: the "
            "metrics above are of a stack without it"
        )
    if errors:  # the metrics above are kept for debugging
        logs = str(Path(summary["out"]) / "logs")
        err.print(f"[red]error:[/red] {escape(evaluation_error_message(errors, logs))}")
    if errors or summary["services_died"]:
        raise typer.Exit(1)
