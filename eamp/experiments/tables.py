"""The tables of ``eamp bench exp2`` / ``exp3``, from the stored episode results (pure).

Aggregation (:func:`aggregate`): per (level, method) ``srate`` is the fraction of successful
episodes (no collision, no timeout); ``ttc`` is the mean over trials of each episode's min TTC
(an episode in which no agent ever came within the 5 s TTC horizon counts as the horizon, 5 s);
``ftime``, ``tlen`` and ``svar`` are means over the successful episodes (a collision or a
stagnation ends an episode early, which would otherwise look "fast"). :func:`markdown_table`
lays the rows out like the paper's Tables III and IV.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

from eamp.experiments.results import LEVELS

TTC_HORIZON_S = 5.0  # services.world.metrics.TTC_HORIZON_S (kept literal: no heavy import)
METHOD_ORDER = {"rda": 0, "ocp": 1, "pcs": 2, "eamp": 3}  # the tables' row order


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def aggregate(records: Sequence[dict[str, Any]], by_level: bool = True) -> list[dict[str, Any]]:
    """Rows ``{level?, method, srate, ttc, ftime, tlen, svar, n, n_success, n_ttc, ...}``."""
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        cells.setdefault((r.get("task_group", "") if by_level else "", r["method"]), []).append(r)
    rows = []
    level_rank = {lv: i for i, lv in enumerate(LEVELS)}
    for (level, method), rs in sorted(
        cells.items(), key=lambda kv: (level_rank.get(kv[0][0], 9), METHOD_ORDER.get(kv[0][1], 9))
    ):
        ok = [r for r in rs if r["success"]]
        ttcs = [TTC_HORIZON_S if r["min_ttc"] is None else float(r["min_ttc"]) for r in rs]
        row: dict[str, Any] = {"level": level} if by_level else {}
        row.update(
            method=method,
            srate=len(ok) / len(rs),
            ttc=_mean(ttcs),
            ftime=_mean([r["ftime"] for r in ok]),
            tlen=_mean([r["tlen"] for r in ok]),
            svar=_mean([r["svar"] for r in ok]),
            n=len(rs),
            n_success=len(ok),
            n_ttc=sum(1 for r in rs if r["min_ttc"] is not None),  # episodes with a finite TTC
            collisions=sum(1 for r in rs if r["collision"]),
            timeouts=sum(1 for r in rs if r["timeout"]),
            triggers=_mean([float(r["triggers"]) for r in rs]),
            # None when a stored result predates the metric (not a count of zero)
            road_departures=None
            if any("road_departures" not in r for r in rs)
            else sum(r["road_departures"] for r in rs),
            # ticks driven by a controller fallback, by kind, over the cell (None: as above)
            fallbacks=None
            if any("fallbacks" not in r for r in rs)
            else dict(sorted(sum((Counter(r["fallbacks"]) for r in rs), Counter()).items())),
        )
        rows.append(row)
    return rows


def format_value(v: Any, nd: int = 2) -> str:
    """A table cell: ``-`` for None, a float to ``nd`` decimals."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def markdown_table(rows: Sequence[dict[str, Any]], by_level: bool = True) -> str:
    """A Markdown table like the paper's Table III (by level) or Table IV; best in bold."""
    cols = [
        ("srate", "SRate (%) ↑", max, lambda v: f"{100 * v:.0f}"),
        ("ttc", "TTC (s) ↑", max, lambda v: f"{v:.2f}"),
        ("ftime", "FTime (s) ↓", min, lambda v: f"{v:.2f}"),
        ("tlen", "TLen (m) ↓", min, lambda v: f"{v:.2f}"),
        ("svar", "SVar (m/s) ↓", min, lambda v: f"{v:.2f}"),
    ]
    if not by_level:
        cols = [c for c in cols if c[0] != "ttc"]
    head = (["Level"] if by_level else []) + ["Method"] + [c[1] for c in cols] + ["Off-road", "n"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r.get("level", ""), []).append(r)
    for level, rs in groups.items():
        best = {}
        for key, _, pick, fmt in cols:
            vals = [fmt(r[key]) for r in rs if r[key] is not None]
            if vals:
                best[key] = fmt(pick(r[key] for r in rs if r[key] is not None))
        for i, r in enumerate(rs):
            cells = ([level.capitalize() if i == 0 else ""] if by_level else []) + [
                r["method"].upper()
            ]
            for key, _, _, fmt in cols:
                if r[key] is None:
                    cells.append("-")
                    continue
                s = fmt(r[key])
                cells.append(f"**{s}**" if len(rs) > 1 and s == best.get(key) else s)
            cells += [format_value(r.get("road_departures")), str(r["n"])]  # a count: never bold
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
