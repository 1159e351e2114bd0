"""``eamp bench compare A B``: two experiment result directories, episode by episode.

Lockstep episodes are deterministic, so a change that should not alter behaviour (a refactor,
a faster solver build, a new transport) must leave every episode's outcome identical, and a
change that should (a new student) is judged by which seeds moved. This reads the
``episodes/*.json`` files that ``eamp bench exp2`` / ``exp3`` write and says which.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import typer

# what it was run under: episodes run under different conditions are not compared
CONDITION_KEYS = ("scenario_arg", "method", "seed", "mode", "latency_profile", "time_limit_s")
# what a stored result carries besides the episode's outcome
PROVENANCE_KEYS = (
    "scenario",
    "code_version",
    "models",
    "settings",
    "controller_config",
    "scenario_digest",
    "metrics_version",
    "wall_with_setup_s",
    "platform",
)
SHOW = 8  # episodes named per one-side-only list on the terminal
REQUIRED = ("task_group", "success", "state", *CONDITION_KEYS)


def outcome(rec: dict[str, Any]) -> dict[str, Any]:
    """Everything of a result that must repeat exactly in lockstep (the metrics, reason,
    trigger delays, watchdog stops, ticks ...): the episode summary less wall time, paths,
    conditions and provenance, so a metric added later is compared without a change here."""
    from eamp.experiments.episode import deterministic_metrics  # (imports the bus: lazily)

    skip = {*CONDITION_KEYS, *PROVENANCE_KEYS}
    return {
        k: v
        for k, v in deterministic_metrics(rec).items()
        if k not in skip and not k.startswith("task_")
    }


def load_episodes(out: Path) -> dict[str, dict[str, Any]]:
    """``{episode key: result}`` from ``out/episodes``; a bad file is an error naming it."""
    folder = out / "episodes"
    if not folder.is_dir():
        raise ValueError(f"{out}: no episodes/ folder (not the --out of eamp bench exp2/exp3)")
    found: dict[str, dict[str, Any]] = {}
    for p in sorted(folder.glob("*.json")):
        try:
            rec = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{p}: not a readable JSON episode result ({exc})") from None
        missing = [k for k in REQUIRED if not isinstance(rec, dict) or k not in rec]
        if missing:
            raise ValueError(f"{p}: not an episode result (missing {', '.join(missing)})")
        found[p.stem] = rec
    return found


def _order(key: str) -> tuple[str, int]:
    """Episode keys in seed order (``hard-eamp-s2`` before ``hard-eamp-s10``)."""
    stem, _, seed = key.rpartition("-s")
    return (stem, int(seed)) if seed.isdigit() else (key, -1)


def _same(a: Any, b: Any, rtol: float) -> bool:
    if isinstance(a, float) and isinstance(b, float) and rtol > 0:
        return math.isclose(a, b, rel_tol=rtol, abs_tol=0.0)
    return a == b


def compare_episodes(
    a: dict[str, dict[str, Any]], b: dict[str, dict[str, Any]], rtol: float = 0.0
) -> dict[str, Any]:
    """Pure: which common episodes are identical, changed or not comparable, which exist on
    one side only, and each (level, method) cell's successes on the common episodes.

    ``rtol`` > 0 lets floats differ by that relative amount (e.g. across machines whose
    maths libraries round differently); the default asks for identity."""
    common = sorted(a.keys() & b.keys(), key=_order)
    changed: list[dict[str, Any]] = []
    incomparable: list[dict[str, Any]] = []
    cells: dict[tuple[str, str], dict[str, Any]] = {}
    one_side: set[str] = set()  # fields only one side has (a metric added since): not compared
    for key in common:
        ra, rb = a[key], b[key]
        cond = {k: [ra[k], rb[k]] for k in CONDITION_KEYS if ra[k] != rb[k]}
        if cond:
            incomparable.append({"episode": key, "conditions": cond})
            continue
        oa, ob = outcome(ra), outcome(rb)
        one_side |= oa.keys() ^ ob.keys()
        both = sorted(oa.keys() & ob.keys())
        diff = {k: [oa[k], ob[k]] for k in both if not _same(oa[k], ob[k], rtol)}
        level, method = ra["task_group"], ra["method"]
        cell = cells.setdefault(
            (level, method),
            {
                "level": level,
                "method": method,
                "n": 0,
                "changed": 0,
                "success_a": 0,
                "success_b": 0,
            },
        )
        cell["n"] += 1
        cell["success_a"] += bool(ra["success"])
        cell["success_b"] += bool(rb["success"])
        if diff:
            cell["changed"] += 1
            changed.append({"episode": key, "fields": diff})
    return {
        "episodes_a": len(a),
        "episodes_b": len(b),
        "common": len(common),
        "identical": len(common) - len(changed) - len(incomparable),
        "changed": changed,
        "incomparable": incomparable,
        "only_a": sorted(a.keys() - b.keys(), key=_order),
        "only_b": sorted(b.keys() - a.keys(), key=_order),
        "cells": [cells[k] for k in sorted(cells)],
        "fields_not_compared": sorted(one_side),
        "rtol": rtol,
    }


def provenance(episodes: dict[str, dict[str, Any]]) -> dict[str, list[Any]]:
    """The distinct code versions, model digests, ``EAMP_*`` settings that matter (as the
    bench's resume check sees them) and modes a directory's results came from."""
    from eamp.provenance import platform_label, relevant_settings

    def distinct(values: Any) -> list[Any]:
        return [json.loads(v) for v in sorted({json.dumps(x, sort_keys=True) for x in values})]

    recs = list(episodes.values())
    return {
        "code_version": distinct(str(r.get("code_version", "")) for r in recs),
        "models": distinct(r.get("models") or {} for r in recs),
        "settings": distinct(relevant_settings(r.get("settings") or {}) for r in recs),
        "controller_config": distinct(r.get("controller_config") for r in recs),
        "scenario_digest": distinct(r.get("scenario_digest") for r in recs),
        "metrics_version": distinct(r.get("metrics_version", 1) for r in recs),
        "mode": distinct(r["mode"] for r in recs),
        "platform": distinct(platform_label(r.get("platform")) for r in recs),
    }


def other_platforms(report: dict[str, Any]) -> bool:
    """Whether the two sides' known numeric platforms differ (a result stored before they
    were recorded is ``unknown``, and is not taken for another one)."""
    a, b = (
        {p for p in report[f"provenance_{s}"]["platform"] if p != "unknown"} for s in ("a", "b")
    )
    return bool(a and b and a != b)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}"
    if isinstance(v, dict):
        return ",".join(f"{k}:{n}" for k, n in sorted(v.items()))
    return str(v)


def _print(report: dict[str, Any], a: Path, b: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    c = Console()
    c.print(
        f"A = {a} ({report['episodes_a']} episodes), B = {b} ({report['episodes_b']}); "
        f"{report['common']} in both: [bold]{report['identical']} identical[/bold], "
        f"{len(report['changed'])} changed, {len(report['incomparable'])} run under other "
        f"conditions; {len(report['only_a'])} only in A, {len(report['only_b'])} only in B"
    )
    for side in ("a", "b"):
        p = report[f"provenance_{side}"]
        c.print(
            f"{side.upper()}: code {', '.join(p['code_version'])}; models {p['models']}; "
            f"controller config {p['controller_config']}; settings {p['settings']}",
            highlight=False,
        )
        c.print(f"{side.upper()}: platform {'; '.join(p['platform'])}", highlight=False)
        if p["mode"] != ["lockstep"]:
            c.print(f"[yellow]{side.upper()} has {p['mode']} episodes: only lockstep repeats")
    if other_platforms(report):
        c.print(
            "[yellow]A and B ran on other numeric platforms: lockstep repeats bit for bit on "
            "one; on another CPU or library build a near tie can fall the other way, and "
            "floats can differ in their last bits (--rtol)"
        )
    if report["changed"]:
        t = Table(title="changed episodes (A -> B)")
        for col in ("episode", "field", "A", "B"):
            t.add_column(col)
        for ch in report["changed"]:
            for i, (k, (va, vb)) in enumerate(ch["fields"].items()):
                sa, sb = _fmt(va), _fmt(vb)
                if sa == sb:  # a difference below the shown digits: show them all
                    sa, sb = repr(va), repr(vb)
                t.add_row(ch["episode"] if i == 0 else "", k, sa, sb)
        c.print(t)
        t = Table(title="successes on the common episodes, per cell")
        for col in ("level", "method", "n", "changed", "success A", "success B"):
            t.add_column(col, justify="left" if col in ("level", "method") else "right")
        for cell in report["cells"]:
            if cell["changed"]:
                t.add_row(
                    cell["level"] or "-",
                    cell["method"],
                    str(cell["n"]),
                    str(cell["changed"]),
                    str(cell["success_a"]),
                    str(cell["success_b"]),
                )
        c.print(t)
    for item in report["incomparable"]:
        c.print(f"not compared: {item['episode']} {item['conditions']}")
    if report["fields_not_compared"]:
        c.print(
            f"[yellow]not compared (only one side's results have them): "
            f"{', '.join(report['fields_not_compared'])}"
        )
    for side in ("only_a", "only_b"):
        names = report[side]
        if names:
            more = f" ... ({len(names) - SHOW} more; --json lists all)" if len(names) > SHOW else ""
            c.print(f"only in {side[-1].upper()}: {', '.join(names[:SHOW])}{more}")


def bench_compare(
    a: Path = typer.Argument(..., help="--out of one eamp bench exp2/exp3 run"),
    b: Path = typer.Argument(..., help="--out of the other"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    rtol: float = typer.Option(
        0.0, min=0.0, help="relative tolerance for float metrics (default: identical)"
    ),
    fail_on_change: bool = typer.Option(
        False,
        "--fail-on-change",
        help="exit 1 if an episode changed, ran under other conditions or is on one side only",
    ),
    allow_missing: bool = typer.Option(
        False, "--allow-missing", help="with --fail-on-change: episodes on one side only pass"
    ),
) -> None:
    """Compare two experiment result directories episode by episode.

    Lockstep runs are deterministic: did a change alter any outcome, and which seeds moved?"""
    if allow_missing and not fail_on_change:  # it would change nothing: say so
        raise typer.BadParameter(
            "only has an effect with --fail-on-change", param_hint="--allow-missing"
        )
    try:
        ea, eb = load_episodes(a), load_episodes(b)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    report = compare_episodes(ea, eb, rtol)
    report["provenance_a"], report["provenance_b"] = provenance(ea), provenance(eb)
    report["a"], report["b"] = str(a), str(b)
    report["other_platforms"] = other_platforms(report)
    if json_out:
        sys.stdout.write(json.dumps(report) + "\n")
    else:
        _print(report, a, b)
    missing = not allow_missing and (report["only_a"] or report["only_b"])
    if fail_on_change and (report["changed"] or report["incomparable"] or missing):
        raise typer.Exit(1)
