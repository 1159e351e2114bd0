"""Grouped bar charts of the experiment tables (Table III by level, Table IV by method).

The bars are the rows' means (:func:`eamp.experiments.tables.aggregate`); with the
per-episode results at hand they carry the spread (±1 s.d.), a TTC that holds episodes
counted at the horizon is marked, and a missing value is written n/a. Methods are told apart
by Okabe-Ito colours and, where two would print as the same grey, by hatches.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eamp.experiments.figure import figure, save_figure
from eamp.experiments.results import LEVELS
from eamp.experiments.tables import TTC_HORIZON_S

METHOD_COLOURS = {"rda": "#999999", "ocp": "#56B4E9", "pcs": "#009E73", "eamp": "#D55E00"}
METHOD_HATCHES = {"rda": "", "ocp": "////", "pcs": "\\\\\\\\", "eamp": ""}
OTHER_METHOD_COLOUR = "#999999"  # a method a plug-in adds

#: the tables' column heads (bench.markdown_table), and the factor from a row's value
METRIC_LABELS = {
    "srate": ("SRate (%) ↑", 100.0),
    "ttc": ("TTC (s) ↑", 1.0),
    "ftime": ("FTime (s) ↓", 1.0),
    "tlen": ("TLen (m) ↓", 1.0),
    "svar": ("SVar (m/s) ↓", 1.0),
}
#: over the successful episodes of a cell only (as in the tables)
OVER_SUCCESSES = ("ftime", "tlen", "svar")


def _cell_values(records: Sequence[dict[str, Any]], by_level: bool) -> dict[tuple, dict]:
    """Per (level, method) cell and metric, the per-episode values the row's mean is of
    (as bench.aggregate takes them: TTC of every episode with the horizon for none, FTime,
    TLen and SVar of the successful ones): for the spread, which the rows do not keep."""
    out: dict[tuple, dict[str, list[float]]] = {}
    for r in records:
        cell = out.setdefault(
            (r.get("task_group", "") if by_level else "", r["method"]),
            {"ttc": [], "ftime": [], "tlen": [], "svar": []},
        )
        cell["ttc"].append(TTC_HORIZON_S if r["min_ttc"] is None else float(r["min_ttc"]))
        if r["success"]:
            for k in OVER_SUCCESSES:
                cell[k].append(float(r[k]))
    return out


def _std(values: Sequence[float]) -> float | None:
    """The sample standard deviation, None under two values (no spread to show)."""
    if len(values) < 2:
        return None
    m = sum(values) / len(values)
    return math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


@dataclass(frozen=True)
class Bar:
    """One bar of a grouped chart, as drawn (for a caller or a test)."""

    metric: str
    group: str
    method: str
    height: float | None  # None: no value (drawn as "n/a")
    std: float | None
    n: int
    capped: int  # TTC: episodes without a finite TTC, counted at the horizon


def draw_grouped(
    axes: Sequence[Any],
    rows: Sequence[dict[str, Any]],
    group_key: str | None,
    metrics: Sequence[str],
    records: Sequence[dict[str, Any]] | None = None,
) -> list[Bar]:
    """One axes per metric: a bar per method (and level), labelled with the table's head
    and unit, SRate in %, ±1 s.d. over the episodes where ``records`` are given, "n/a"
    where a row has no value, a "*" on a TTC bar that holds episodes at the capped horizon
    (a dotted line marks it). Returns the bars drawn."""
    groups = sorted({r[group_key] for r in rows}, key=_level_order) if group_key else [""]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    cells = _cell_values(records, bool(group_key)) if records else {}
    w = 0.8 / max(len(methods), 1) if group_key else 0.7
    drawn: list[Bar] = []
    for ax, metric in zip(axes, metrics, strict=True):
        label, factor = METRIC_LABELS.get(metric, (metric, 1.0))
        top = 0.0
        for j, meth in enumerate(methods):
            labelled = False  # a method's first bar names it in the legend, at any level
            for gi, g in enumerate(groups):
                row = next(
                    (
                        r
                        for r in rows
                        if r["method"] == meth and (not group_key or r[group_key] == g)
                    ),
                    None,
                )
                if row is None:
                    continue
                x = gi + (j - (len(methods) - 1) / 2) * w if group_key else j
                val = row.get(metric)
                spread = _std(cells.get((g, meth), {}).get(metric, []))
                capped = row["n"] - row.get("n_ttc", row["n"]) if metric == "ttc" else 0
                drawn.append(
                    Bar(
                        metric,
                        g,
                        meth,
                        None if val is None else factor * val,
                        None if spread is None else factor * spread,
                        row["n"],
                        capped,
                    )
                )
                if val is None:
                    ax.text(x, 0, "n/a", rotation=90, ha="center", va="bottom", fontsize=6)
                    continue
                h = factor * val
                ax.bar(
                    x,
                    h,
                    w,
                    yerr=None if spread is None else factor * spread,
                    capsize=1.5,
                    error_kw={"lw": 0.6},
                    color=METHOD_COLOURS.get(meth, OTHER_METHOD_COLOUR),
                    hatch=METHOD_HATCHES.get(meth, ""),
                    edgecolor="#333333",
                    lw=0.4,
                    label=None if labelled else meth.upper(),
                )
                labelled = True
                top = max(top, h + (factor * spread if spread else 0.0))
                if capped:
                    ax.text(x, h, "*", ha="center", va="bottom", fontsize=8)
        if metric == "ttc":
            ax.axhline(TTC_HORIZON_S, ls=":", lw=0.7, c="k")
            top = max(top, TTC_HORIZON_S)
        ax.set_ylim(0, 1.15 * top if top > 0 else 1.0)  # headroom for the marks
        ax.set_title(label, fontsize=8)
        if group_key:
            ax.set_xticks(range(len(groups)), [str(g).capitalize() for g in groups])
        else:
            ax.set_xticks(range(len(methods)), [m.upper() for m in methods], rotation=0)
        ax.tick_params(labelsize=7)
    return drawn


def _caption(rows: Sequence[dict[str, Any]], metrics: Sequence[str], note: str | None) -> str:
    """What a reader needs to read the bars: n, what FTime/TLen/SVar are over, the spread,
    the TTC cap (and the bench's scenarios, seeds and latency profile in ``note``)."""
    ns = sorted({r["n"] for r in rows})
    parts = [note] if note else []
    what = f"{ns[0]}" if len(ns) == 1 else f"{ns[0]}-{ns[-1]}"
    parts.append(f"n = {what} episode{'' if ns == [1] else 's'} per bar")
    over = [METRIC_LABELS[m][0].split(" (")[0] for m in metrics if m in OVER_SUCCESSES]
    if over:
        parts.append(f"{', '.join(over)} over the successful episodes")
    if "ttc" in metrics:
        parts.append(
            f"TTC *: holds episodes with no finite TTC, counted at the "
            f"{TTC_HORIZON_S:g} s horizon (dotted line)"
        )
    return "; ".join(parts)


def _grouped(
    rows: Sequence[dict[str, Any]],
    group_key: str | None,
    metrics: list[str],
    path: Path,
    records: Sequence[dict[str, Any]] | None = None,
    note: str | None = None,
) -> Path:
    with figure(1.45 * len(metrics) + 0.3, 2.3, layout="constrained") as fig:
        axes = fig.subplots(1, len(metrics), squeeze=False)[0]
        bars = draw_grouped(axes, rows, group_key, metrics, records)
        cap = _caption(rows, metrics, note)
        if records and any(b.std is not None for b in bars):
            cap += "; error bars: ±1 s.d."
        if group_key:  # exp3 names the methods under its bars
            fig.legend(
                handles=axes[0].get_legend_handles_labels()[0],
                loc="outside upper center",
                ncol=len(axes[0].get_legend_handles_labels()[0]),
                frameon=False,
                fontsize=7,
            )
        fig.text(0.5, 0.0, textwrap.fill(cap, 130), ha="center", va="top", fontsize=6)
        return save_figure(fig, path)


def _level_order(level: str) -> int:
    order = list(LEVELS)  # easy, medium, hard; a level of one's own after them
    return order.index(level) if level in order else len(order)


def plot_exp2(
    rows: Sequence[dict[str, Any]],
    path: Path,
    records: Sequence[dict[str, Any]] | None = None,
    note: str | None = None,
) -> Path:
    """Table III as bars by level; ``records`` (the per-episode results) add the spread,
    ``note`` a line on what was run."""
    return _grouped(rows, "level", ["srate", "ttc", "ftime", "tlen", "svar"], path, records, note)


def plot_exp3(
    rows: Sequence[dict[str, Any]],
    path: Path,
    records: Sequence[dict[str, Any]] | None = None,
    note: str | None = None,
) -> Path:
    """Table IV as bars by method (as :func:`plot_exp2`)."""
    return _grouped(rows, None, ["srate", "ftime", "tlen", "svar"], path, records, note)
