"""``eamp bench exp2`` / ``exp3``: the paper's Experiments 2 and 3, parallel and resumable.

This module plans an experiment's episodes (:func:`plan_exp2`, :func:`plan_exp3`), checks
what they need before any stack starts, runs what is missing (:func:`run_experiment`) and
writes and prints the report. Its parts: :mod:`~eamp.experiments.results` (one result file
per episode, and which of them resume), :mod:`~eamp.experiments.pool` (the parallel
workers, each with its own stack), :mod:`~eamp.experiments.tables` (aggregation and the
Markdown table, pure), :mod:`eamp.provenance` (the digests and settings a result records).
"""

from __future__ import annotations

import json
import os
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import typer

from eamp.experiments.methods import LATENCY_OPTION_HELP, check_latency_profile
from eamp.experiments.pool import run_tasks
from eamp.experiments.results import LEVELS, Provenance, Task, load_result, trace_path
from eamp.experiments.tables import METHOD_ORDER, aggregate, format_value, markdown_table
from eamp.provenance import platform_label
from shared.files import write_atomic, write_json

EXP2_METHODS = ("rda", "ocp", "pcs", "eamp")
EXP3_SCENARIO = "highway-brake"
EXP3_METHODS = ("ocp", "eamp")


def plan_exp2(
    trials: int,
    first_seed: int = 0,
    methods: Sequence[str] = EXP2_METHODS,
    levels: Sequence[str] = tuple(LEVELS),
    time_limit_s: float | None = None,
) -> list[Task]:
    return [
        Task("exp2", lv, LEVELS[lv], m, first_seed + i, i == 0, time_limit_s)
        for lv in levels
        for m in methods
        for i in range(trials)
    ]


def plan_exp3(
    trials: int,
    first_seed: int = 0,
    methods: Sequence[str] = EXP3_METHODS,
    scenario: str = EXP3_SCENARIO,
    time_limit_s: float | None = None,
) -> list[Task]:
    return [
        Task("exp3", "", scenario, m, first_seed + i, i == 0, time_limit_s)
        for m in methods
        for i in range(trials)
    ]


# --- experiments ---------------------------------------------------------------------------
def _check(methods: Sequence[str], scenarios: Sequence[str] = ()) -> None:
    """Before any stack starts: the models the methods load, and the scenarios (a name that
    is not one fails here, by name, not in every episode)."""
    from rich.console import Console

    from eamp.experiments.methods import backend_notes, check_models, get_method
    from eamp.experiments.stack import check_world_mode
    from services.world.scenarios import load_scenario

    check_world_mode("lockstep")
    err = Console(stderr=True)
    if names := os.environ.get("EAMP_PLUGINS"):  # once: every method's stack imports them
        err.print(f"plug-in modules {names} (EAMP_PLUGINS)", highlight=False, markup=False)
    for m in methods:
        method = get_method(m)
        for note in backend_notes(method, plugins=False):
            err.print(note, highlight=False, markup=False)
        check_models(method)
    for sc in scenarios:
        load_scenario(sc)


def run_experiment(
    exp: str,
    tasks: list[Task],
    out: Path,
    workers: int,
    latency_profile: str,
    show_progress: bool = True,
    run: bool = True,
    pin: bool | None = None,
) -> dict[str, Any]:
    """Run what is missing (unless ``run`` is False), aggregate everything planned that has
    a result, write table/rows/plots. ``pin``: whether each worker's stack keeps to one CPU
    (None: when there are as many workers as CPUs). A run holds ``out`` (a second command
    into the same folder is refused); a report alone does not."""
    from eamp.experiments.outdir import claimed
    from eamp.experiments.run import check_out_dir

    check_out_dir(out)
    args = (exp, tasks, out, workers, latency_profile, show_progress, run, pin)
    if not run:
        return _run_experiment(*args)
    with claimed(out):
        return _run_experiment(*args)


def _run_experiment(
    exp: str,
    tasks: list[Task],
    out: Path,
    workers: int,
    latency_profile: str,
    show_progress: bool,
    run: bool,
    pin: bool | None,
) -> dict[str, Any]:
    from eamp.experiments import bars, plots
    from eamp.experiments.figure import why_not_drawn
    from eamp.experiments.trace import load_trace

    # a stored result resumes only if it was produced with this run's models and settings;
    # the others are run again (a report alone takes every stored result, and says so)
    now = Provenance.now()
    same_as = now if run else None
    stored = {t: load_result(out, t, latency_profile) for t in tasks}
    redo = {  # stale: task key -> why
        t.key: why
        for t, rec in stored.items()
        if rec is not None and (why := now.differs(rec, t.method, t.scenario))
    }
    if redo:
        k, why = next(iter(redo.items()))
        what = "are run again" if run else "are in this report anyway (--report-only)"
        sys.stderr.write(
            f"{len(redo)} stored result(s) in {out} were produced with other models or "
            f"settings and {what} (e.g. {k}: {why}); give an ablation its own --out\n"
        )
    todo = [t for t, rec in stored.items() if rec is None or (run and t.key in redo)]
    stats: dict[str, Any] = {"ran": 0, "errors": [], "episode_wall_s": [], "ticks": []}
    if run:
        stats = run_tasks(todo, out, workers, latency_profile, show_progress, exp, pin)
    out.mkdir(parents=True, exist_ok=True)
    found = [
        (t, r) for t in tasks if (r := load_result(out, t, latency_profile, same_as)) is not None
    ]
    records = [r for _, r in found]
    gaps = {t.key: r["lockstep_gaps"] for t, r in found if r.get("lockstep_gaps")}
    gap_kinds: Counter[str] = Counter()
    for r in records:
        gap_kinds.update(r.get("lockstep_gap_kinds") or {})
    versions = dict(Counter(str(r.get("code_version") or "unknown") for r in records))
    platforms = dict(Counter(platform_label(r.get("platform")) for r in records))
    by_level = exp == "exp2"
    rows = aggregate(records, by_level=by_level)
    md = markdown_table(rows, by_level=by_level)
    scenarios = sorted({t.scenario for t in tasks})
    seeds = sorted({t.seed for t in tasks})
    caption = (  # what the table is of: a custom --scenario looks like Table IV otherwise
        f"{exp} on {', '.join(f'`{x}`' for x in scenarios)}, seeds {seeds[0]}-{seeds[-1]}, "
        f"latency profile `{latency_profile}`\n\n"
        if tasks
        else ""
    )
    write_atomic(out / "table.md", caption + md)
    write_json(out / "rows.json", rows, indent=1)
    figures: list[str] = []
    figure_errors: dict[str, str] = {}  # file name -> why it was not drawn (a warning)

    def draw(name: str, make: Callable[[Path], Path]) -> None:
        try:
            figures.append(str(make(out / name)))
        except Exception as exc:  # the results are on disk: their report must not be lost
            figure_errors[name] = why_not_drawn(exc)

    if rows:
        chart = bars.plot_exp2 if by_level else bars.plot_exp3
        note = (  # the table's caption, in plain text
            f"{exp} on {', '.join(scenarios)}, seeds {seeds[0]}-{seeds[-1]}, "
            f"latency profile {latency_profile}"
            if tasks
            else None
        )
        draw(f"{exp}.png", lambda p: chart(rows, p, records=records, note=note))
    # the qualitative figures: first trial of each cell, methods side by side
    groups = sorted({t.group for t in tasks})
    for g in groups:
        cell = [t for t in tasks if t.group == g and t.trace]
        cell.sort(key=lambda t: METHOD_ORDER.get(t.method, 9))
        paths = [trace_path(out, t) for t in cell if trace_path(out, t).is_file()]
        if paths:
            name = "fig7.png" if exp == "exp3" else f"traj-{g}.png"
            draw(name, lambda p, paths=paths: plots.plot_fig7([load_trace(t) for t in paths], p))
    walls = stats["episode_wall_s"]
    ticks = stats["ticks"]
    return {
        "experiment": exp,
        "scenarios": scenarios,
        "latency_profile": latency_profile,
        "rows": rows,
        "episodes_planned": len(tasks),
        "episodes_run_now": stats["ran"],
        "episodes_resumed": len(tasks) - len(todo),
        "episodes_stale": len(redo),
        "episodes_missing": len(tasks) - len(records),
        "report_only": not run,
        "errors": stats["errors"],
        # episodes that were not exact lockstep (a wait ran out): key -> ticks with gaps
        "lockstep_gaps": gaps,
        "lockstep_gap_kinds": dict(sorted(gap_kinds.items())),  # gap name -> ticks, summed
        # code version -> episodes; resuming compares models and settings, not the code, so
        # more than one version means the table mixes code (a warning says so)
        "code_versions": versions,
        # numeric platform -> episodes: more than one means floats may differ in the last
        # bits between the table's episodes (another CPU or library build; a warning says so)
        "platforms": platforms,
        "wall_s": round(stats.get("wall_s", 0.0), 1),
        "episode_wall_mean_s": round(sum(walls) / len(walls), 2) if walls else None,
        "ms_per_tick": round(1000 * sum(walls) / sum(ticks), 2) if ticks else None,
        "pinned": stats.get("pinned", False),
        # the CPUs each worker (and its stack) could run on, read back in the worker
        "worker_cpus": [cpus for _, cpus in sorted(stats.get("worker_cpus", {}).items())],
        "table_md": str(out / "table.md"),
        "figures": figures,
        "figure_errors": figure_errors,
        "out": str(out),
    }


def _print(report: dict[str, Any], json_out: bool) -> None:
    from rich.console import Console
    from rich.markup import escape

    from eamp.figures import json_line

    # warnings go to stderr, also with --json; a path cut in two cannot be pasted: no wrap
    err = Console(stderr=True, soft_wrap=True)
    if gaps := report["lockstep_gaps"]:
        from eamp.experiments.episode import gap_warning

        err.print(
            "[yellow]warning:[/yellow] "
            + escape(gap_warning(sum(gaps.values()), len(gaps), report.get("lockstep_gap_kinds")))
            + ": "
            + escape(", ".join(sorted(gaps)))
            + ". To run them again, delete their files in "
            + f"{escape(report['out'])}/episodes and give the same command"
        )
    for name, why in (report.get("figure_errors") or {}).items():
        err.print(
            f"[yellow]warning:[/yellow] figure {escape(name)} not drawn ({escape(why)}); the "
            f"results and table are in {escape(report['out'])}"
        )
    if len(versions := report["code_versions"]) > 1:
        err.print(
            f"[yellow]warning:[/yellow] the results in {escape(report['out'])} come from "
            f"{len(versions)} code versions ("
            + escape(", ".join(f"{v}: {n}" for v, n in sorted(versions.items())))
            + "): a resumed run keeps results produced with the same models and settings, "
            "whatever the code was; if the code changed what an episode does, run into an "
            "empty --out"
        )
    platforms = report.get("platforms") or {}
    known = [p for p in platforms if p != "unknown"]  # (unknown: stored before them)
    if len(known) > 1:
        err.print(
            f"[yellow]warning:[/yellow] the results in {escape(report['out'])} come from "
            f"{len(known)} numeric platforms ("
            + escape("; ".join(f"{v}: {n}" for v, n in sorted(platforms.items())))
            + "): lockstep repeats bit for bit on one platform; on another CPU or library "
            "build a near tie can fall the other way"
        )
    if json_out:
        sys.stdout.write(json_line(report))
    else:
        _print_table(report)
    if report["errors"]:  # a script must not read a run whose episodes failed as a success
        err.print(
            f"[red]error:[/red] {len(report['errors'])} episode(s) failed (the first: "
            f"{escape(str(report['errors'][0].get('error', ''))[:300])})"
        )
        raise typer.Exit(1)
    if report["episodes_missing"] and not report["report_only"]:  # a worker died, say
        err.print(
            f"[red]error:[/red] {report['episodes_missing']} of {report['episodes_planned']} "
            "planned episode(s) have no result, and no error says why (was a worker "
            "killed?); the table is of the others. Give the same command to run them"
        )
        raise typer.Exit(1)


def _print_table(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    rows = report["rows"]
    t = Table(title=f"{report['experiment']} ({report['latency_profile']} latency profile)")
    keys = [
        k
        for k in ("level", "method", "srate", "ttc", "ftime", "tlen", "svar", "n")
        if rows and k in rows[0]
    ]
    for k in keys:
        t.add_column(k, justify="left" if k in ("level", "method") else "right")
    for r in rows:
        t.add_row(*[format_value(r[k], 3) for k in keys])
    c = Console()
    c.print(t)
    c.print(
        f"{report['episodes_run_now']} episodes run now, {report['episodes_resumed']} resumed, "
        f"{report['episodes_stale']} stale, {report['episodes_missing']} missing, "
        f"{len(report['errors'])} errors; {report['wall_s']} s wall"
        + (  # none ran now (all resumed): no per-episode figures
            f", {report['episode_wall_mean_s']} s per episode, {report['ms_per_tick']} ms per tick"
            if report["episode_wall_mean_s"] is not None
            else ""
        )
    )
    if report["pinned"]:  # what each worker read back, so a failed pin shows
        cpus = report["worker_cpus"]
        where = ", ".join(f"worker {i}: CPU {','.join(map(str, c))}" for i, c in enumerate(cpus))
        c.print(f"pinned ({where})")
    c.print(f"table: {report['table_md']}")
    for f in report["figures"]:
        c.print(f"figure: {f}")


def _guard(fn):
    """Clear errors for missing models / bad options; Ctrl-C stops every process cleanly."""
    from rich.console import Console
    from rich.markup import escape

    from eamp.experiments.methods import MissingModelError, UnknownMethodError
    from shared.plugins import PluginError

    err = Console(stderr=True, soft_wrap=True)  # never cut a path in an error message
    try:
        return fn()
    except (MissingModelError, UnknownMethodError, PluginError, ValueError) as exc:
        err.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        err.print("[yellow]interrupted; finished episodes are kept (rerun to resume)[/yellow]")
        raise typer.Exit(130) from None


def _names(csv: str | None, default: Sequence[str], option: str) -> list[str]:
    """A comma-separated option as names, each once (a repeated method would count its
    episodes twice in the table), in the order given; ``default`` when it is not given."""
    if csv is None:
        return list(default)
    names = list(dict.fromkeys(m.strip().lower() for m in csv.split(",") if m.strip()))
    if not names:
        raise typer.BadParameter(f"no name in {csv!r}", param_hint=option)
    return names


def _check_report(exp: str, methods: Sequence[str], out: Path) -> None:
    """--report-only reads what is there: it refuses a directory without episodes or one of
    another experiment, instead of writing an empty table over it; and unknown method names."""
    from eamp.experiments.methods import get_method

    for m in methods:
        get_method(m)
    stored = sorted((out / "episodes").glob("*.json")) if out.is_dir() else []
    if not stored:
        raise ValueError(f"--report-only: {out} holds no episodes (nothing to report)")
    kinds: Counter[str] = Counter()
    for p in stored:
        try:
            kind = str(json.loads(p.read_text()).get("task_exp"))
        except (OSError, ValueError, AttributeError):
            continue
        if kind == exp:  # one is enough: the run reads them all next
            return
        kinds[kind] += 1
    if kinds:
        other = ", ".join(f"{k} ({n})" for k, n in kinds.most_common())
        raise ValueError(f"--report-only: {out} holds results of {other}, not of {exp}")


def _pin_option() -> Any:
    """The ``--pin/--no-pin`` option that both experiments take."""
    return typer.Option(
        None,
        "--pin/--no-pin",
        help="keep each worker's stack on its own CPU (default: when --workers equals the "
        "CPUs available; results are the same either way)",
        show_default=False,
    )


def bench_exp2(
    trials: int = typer.Option(20, min=1, help="trials (seeds) per level and method"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    workers: int = typer.Option(2, min=1, max=64, help="parallel stacks (each a whole stack)"),
    out: Path = typer.Option(Path("runs/exp2"), help="results directory (resumable)"),
    latency_profile: str = typer.Option("paper", help=LATENCY_OPTION_HELP),
    first_seed: int = typer.Option(0, min=0, help="seed of the first trial"),
    methods: str = typer.Option(
        None, help="comma-separated subset of rda,ocp,pcs,eamp, or methods a plug-in registers"
    ),
    levels: str = typer.Option(None, help="comma-separated subset of easy,medium,hard"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar on stderr"),
    report_only: bool = typer.Option(
        False, "--report-only", help="run nothing: tables and figures from the stored results"
    ),
    pin: bool | None = _pin_option(),
) -> None:
    """Experiment 2 (Table III): logistics easy/medium/hard x RDA, OCP, PCS, EAMP."""
    ms = _names(methods, EXP2_METHODS, "--methods")
    lv = _names(levels, tuple(LEVELS), "--levels")

    def go() -> dict[str, Any]:
        bad = sorted(set(lv) - set(LEVELS))
        if bad:
            raise ValueError(f"unknown level(s) {bad}; known: {', '.join(LEVELS)}")
        if report_only:
            _check_report("exp2", ms, out)
        else:
            _check(ms)
        tasks = plan_exp2(trials, first_seed, ms, lv)
        lp = check_latency_profile(latency_profile)  # canonical: results resume by it
        return run_experiment("exp2", tasks, out, workers, lp, progress, not report_only, pin)

    _print(_guard(go), json_out)


def bench_exp3(
    trials: int = typer.Option(20, min=1, help="trials (seeds) per method"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    workers: int = typer.Option(2, min=1, max=64, help="parallel stacks (each a whole stack)"),
    out: Path = typer.Option(Path("runs/exp3"), help="results directory (resumable)"),
    latency_profile: str = typer.Option("paper", help=LATENCY_OPTION_HELP),
    first_seed: int = typer.Option(0, min=0, help="seed of the first trial"),
    methods: str = typer.Option(
        None,
        help="comma-separated, of rda,ocp,pcs,eamp or methods a plug-in registers (default: "
        "ocp,eamp as in Table IV)",
    ),
    scenario: str = typer.Option(EXP3_SCENARIO, help="scenario name or file"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar on stderr"),
    report_only: bool = typer.Option(
        False, "--report-only", help="run nothing: tables and figures from the stored results"
    ),
    pin: bool | None = _pin_option(),
) -> None:
    """Experiment 3 (Table IV, Fig. 7): highway-brake x OCP, EAMP."""
    ms = _names(methods, EXP3_METHODS, "--methods")

    def go() -> dict[str, Any]:
        if report_only:
            _check_report("exp3", ms, out)
        else:
            _check(ms, [scenario])
        tasks = plan_exp3(trials, first_seed, ms, scenario)
        lp = check_latency_profile(latency_profile)  # canonical: results resume by it
        return run_experiment("exp3", tasks, out, workers, lp, progress, not report_only, pin)

    _print(_guard(go), json_out)


__all__ = [
    "LEVELS",
    "plan_exp2",
    "plan_exp3",
    "run_experiment",
]
