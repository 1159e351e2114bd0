"""Figures from traces and experiment rows (matplotlib, imported inside functions).

Each figure is a :class:`matplotlib.figure.Figure` on its own Agg canvas, never pyplot: the
process's backend and pyplot's figure list are left as they were (a notebook keeps its own),
and a figure is freed with its last reference, also when drawing it raised. The format is
the file's suffix (``.png``, ``.pdf``, ``.svg``, ...).

- :func:`plot_bev`: bird's-eye view of the road corridor, the ego path (coloured by speed),
  the tracks of the perceived agents and boxes at the trigger edges;
- :func:`plot_speed`: the speed profile with the trigger and the active-strategy bars over
  time (the paper's Fig. 7 bottom row);
- :func:`plot_fig7`: both for several methods side by side (Fig. 7 / Fig. 9 comparisons);
- :func:`plot_exp2` / :func:`plot_exp3`: grouped bars of the experiment tables.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eamp.experiments.trace import TraceFile

if TYPE_CHECKING:
    from matplotlib.figure import Figure

STRATEGY_COLOURS = {
    "cruise": "#4c72b0",
    "follow": "#55a868",
    "yield": "#dd8452",
    "nudge": "#8172b3",
    "overtake": "#937860",
    "stop": "#c44e52",
}
CLASS_COLOURS = {
    "car": "#1f77b4",
    "two_wheeler": "#9467bd",
    "pedestrian": "#2ca02c",
    "unknown": "#ff7f0e",
}
METHOD_COLOURS = {"rda": "#7f7f7f", "ocp": "#1f77b4", "pcs": "#2ca02c", "eamp": "#d62728"}
TRIGGER_COLOUR = "#333333"  # apart from every strategy's (stop is a red)
NOMINAL_COLOUR = "#dddddd"  # no strategy active: the controller's nominal template
EGO_BOX_COLOUR = "#ffffff"  # opaque, black outline: apart from the path and every class
#: the ego path's speed colours: greys (light: slow, black: fast), a hue no class has, and
#: in print still a speed; the path is outlined and drawn over the agents' tracks
EGO_CMAP = ("Greys", 0.3, 1.0)
#: the ego's box in the BEV for a trace that does not say its size (eamp.trace/1)
EGO_BOX_M = (1.6, 0.9)
MAX_EDGE_BOXES = 6  # boxes for the first trigger edges only; more would hide the map


@contextmanager
def _figure(width_in: float, height_in: float, layout: str | None = None) -> Iterator[Figure]:
    """A figure outside pyplot (no backend switch, nothing to close), cleared on the way out
    so that a traceback holding it keeps no drawing alive."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout=layout)
    FigureCanvasAgg(fig)
    try:
        yield fig
    finally:
        fig.clear()


def _save(fig: Figure, path: Path, dpi: int = 200) -> Path:
    """Write ``fig`` in the format of ``path``'s suffix, cropped to what is drawn."""
    fmt = Path(path).suffix.lstrip(".").lower()
    known = fig.canvas.get_supported_filetypes()
    if fmt not in known:
        raise ValueError(f"{path}: no figure format {fmt!r}; known: {', '.join(sorted(known))}")
    fig.savefig(path, format=fmt, dpi=dpi, bbox_inches="tight", pad_inches=0.03)
    return Path(path)


def _spans(ts: Sequence[float], on: Sequence[Any], dt: float) -> list[tuple[float, float, Any]]:
    """Merge consecutive ticks with the same truthy value into (start, width, value)."""
    out: list[tuple[float, float, Any]] = []
    start = None
    cur = None
    for t, v in zip(ts, on, strict=True):
        if v != cur:
            if cur and start is not None:
                out.append((start, t - start, cur))
            start, cur = t, v
    if cur and start is not None and ts:
        out.append((start, ts[-1] + dt - start, cur))
    return out


@dataclass(frozen=True)
class Scales:
    """What panels side by side share, so that they compare: one time axis (0 to
    ``t_end_s``), one speed range (0 to ``v_max_mps``: the colour of the ego path and the
    speed axis) and, for the maps, one extent (None: each map its own)."""

    t_end_s: float
    v_max_mps: float
    xlim: tuple[float, float] | None = None
    ylim: tuple[float, float] | None = None


def _dt(trace: TraceFile) -> float:
    ts = [t["t_s"] for t in trace.ticks]
    return (ts[1] - ts[0]) if len(ts) > 1 else 0.05


def scales_of(traces: Sequence[TraceFile]) -> Scales:
    """The common scales of ``traces``: the latest end (last tick + dt, or the final state),
    and the highest of the routes' speed limits and the speeds driven or commanded (a speed
    above the limit is not clipped)."""
    t_end, v_max = 0.0, 0.0
    for tr in traces:
        if tr.ticks:
            t_end = max(t_end, tr.ticks[-1]["t_s"] + _dt(tr))
        path = tr.ego_path()
        if path:
            t_end = max(t_end, path[-1][0])
        v_max = max([v_max, *(g["speed_mps"] for _, g in path)])
        v_max = max([v_max, *(t["cmd"]["speed_mps"] for t in tr.ticks if t["cmd"])])
        if tr.route is not None and tr.route["points"]:
            v_max = max(v_max, max(p[4] for p in tr.route["points"]))
    return Scales(t_end_s=t_end or 1.0, v_max_mps=v_max or 1.0)


def _edges(trace: TraceFile) -> list[float]:
    """Effective times of the rising edges of the filtered trigger bit."""
    out, prev = [], False
    for ev in sorted(trace.triggers, key=lambda e: e["effective_s"]):
        if ev["filtered"] and not prev:
            out.append(ev["effective_s"])
        prev = ev["filtered"]
    return out


def _tracks(trace: TraceFile) -> dict[int, list[list[tuple[float, float, float]]]]:
    """Each perceived object's track, (t, x, y) per tick, cut where it was not perceived for
    more than 2 ticks: a line through a perception gap would draw positions nobody saw."""
    gap = 2.0 * _dt(trace) + 1e-6
    out: dict[int, list[list[tuple[float, float, float]]]] = {}
    for tk in trace.ticks:
        for o in tk["objects"]:
            segs = out.setdefault(o[0], [])
            if not segs or tk["t_s"] - segs[-1][-1][0] > gap:
                segs.append([])
            segs[-1].append((tk["t_s"], o[2], o[3]))
    return out


def _ego_cmap() -> Any:
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    name, lo, hi = EGO_CMAP
    return ListedColormap(colormaps[name]([lo + (hi - lo) * i / 255 for i in range(256)]))


def _title(trace: TraceFile) -> str:
    m = trace.meta
    st = trace.status or {}
    mode = " (realtime)" if m.get("mode") == "realtime" else ""
    return (
        f"{m.get('method', '?').upper()} on {m.get('scenario')} seed {m.get('seed')}{mode}: "
        + str(st.get("state", "?"))
    )


def draw_bev(
    ax: Any,
    trace: TraceFile,
    legend_cols: int | None = None,
    *,
    scales: Scales | None = None,
    colorbar: bool = True,
) -> Any:
    """The map of one episode on ``ax``; returns the ego path's colour mapping (for a shared
    colour bar). ``legend_cols``: the legend's columns (None: one row), fewer for a narrow
    panel; ``scales``: the speed colour range and map extent shared with other panels (None:
    this trace's own); ``colorbar``: a colour bar beside this map."""
    import numpy as np
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.patches import Polygon

    sc = scales or scales_of([trace])
    from matplotlib import patheffects

    mappable = ScalarMappable(norm=Normalize(0.0, sc.v_max_mps), cmap=_ego_cmap())

    if trace.route is not None:
        pts = np.asarray(trace.route["points"], dtype=float)
        xy = pts[:, :2]
        d = np.gradient(xy, axis=0)
        n = np.stack([-d[:, 1], d[:, 0]], axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        left = xy + n * pts[:, 2:3]
        right = xy - n * pts[:, 3:4]
        ax.add_patch(
            Polygon(np.vstack([left, right[::-1]]), closed=True, fc="#e8e8e8", ec="#999999")
        )
        ax.plot(xy[:, 0], xy[:, 1], ls="--", lw=0.8, c="#777777", label="route")
    cls_of = {o[0]: o[1] for tk in trace.ticks for o in tk["objects"]}
    for oid, segs in _tracks(trace).items():  # thin, under the ego path
        c = CLASS_COLOURS.get(cls_of[oid], "k")
        for seg in segs:
            arr = np.asarray([(p[1], p[2]) for p in seg])
            ax.plot(
                arr[:, 0],
                arr[:, 1],
                lw=0.7,
                alpha=0.75,
                c=c,
                zorder=3,
                marker=None if len(seg) > 1 else ".",
                ms=2,
            )
    ego = [(g["x_m"], g["y_m"], g["speed_mps"]) for _, g in trace.ego_path()]
    if len(ego) >= 2:
        e = np.asarray(ego)
        segs = np.stack([e[:-1, :2], e[1:, :2]], axis=1)
        lc = LineCollection(
            segs, cmap=mappable.cmap, norm=mappable.norm, lw=2.2, zorder=4, capstyle="round"
        )
        lc.set_path_effects(
            [patheffects.Stroke(linewidth=3.4, foreground="k"), patheffects.Normal()]
        )
        lc.set_array(e[:-1, 2])
        ax.add_collection(lc)
    if colorbar:
        from mpl_toolkits.axes_grid1 import make_axes_locatable

        cax = make_axes_locatable(ax).append_axes("right", size="1.2%", pad=0.08)
        ax.figure.colorbar(mappable, cax=cax, label="ego speed (m/s)")
    # the ego and the perceived agents at each of the first trigger edges, numbered
    by_t = {round(t["t_s"], 3): t for t in trace.ticks}
    times = sorted(by_t)
    edges = _edges(trace)
    for i, te in enumerate(edges[:MAX_EDGE_BOXES] if times else []):
        tk = by_t[min(times, key=lambda x: abs(x - te))]
        for o in tk["objects"]:
            _box(ax, o[2], o[3], o[4], o[5], o[6], CLASS_COLOURS.get(o[1], "k"))
        if tk["ego"]:
            g = tk["ego"]
            size = (
                trace.meta.get("ego_length_m", EGO_BOX_M[0]),
                trace.meta.get("ego_width_m", EGO_BOX_M[1]),
            )
            _box(ax, g["x_m"], g["y_m"], g["yaw_rad"], *size, EGO_BOX_COLOUR, zorder=6, ego=True)
            ax.annotate(  # above and below the path in turn, so neighbours do not overlap
                f"T{i + 1} {te:.1f}s",
                (g["x_m"], g["y_m"]),
                xytext=(0, 9 if i % 2 == 0 else -14),
                textcoords="offset points",
                ha="center",
                fontsize=7,
                color="k",
                zorder=7,
            )
    from matplotlib.patches import Patch

    ax.plot(
        [],
        [],
        c="#777777",
        lw=2.2,
        path_effects=[patheffects.Stroke(linewidth=3.4, foreground="k"), patheffects.Normal()],
        label="ego path (grey: speed)",
    )
    for cls, c in CLASS_COLOURS.items():
        ax.plot([], [], c=c, label=cls)
    extra = []
    if edges:
        shown = min(len(edges), MAX_EDGE_BOXES)
        what = f"first {shown} of {len(edges)}" if len(edges) > shown else f"{shown}"
        extra = [
            Patch(fc=EGO_BOX_COLOUR, ec="k", lw=0.9, label=f"ego at trigger edge T ({what})"),
            Patch(fc="#bbbbbb", ec="k", lw=0.4, label="agents at that edge"),
        ]
    ax.set_aspect("equal")
    ax.autoscale_view()
    if sc.xlim is not None:
        ax.set_xlim(*sc.xlim)
    if sc.ylim is not None:
        ax.set_ylim(*sc.ylim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    handles = ax.get_legend_handles_labels()[0] + extra
    ax.legend(
        handles=handles,
        fontsize=6,
        ncol=legend_cols or len(handles),
        loc="lower center",
        bbox_to_anchor=(0.5, 1.0),
        frameon=False,
    )
    rows = math.ceil(len(handles) / (legend_cols or len(handles)))
    ax.set_title(_title(trace), fontsize=9, pad=6 + 10 * rows)  # above the legend
    return mappable


def _box(
    ax: Any,
    x: float,
    y: float,
    yaw: float,
    length: float,
    width: float,
    c: str,
    zorder: int = 5,
    ego: bool = False,
) -> None:
    from matplotlib.patches import Polygon

    cs, sn = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    corners = [
        (x + cs * lx - sn * ly, y + sn * lx + cs * ly)
        for lx, ly in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))
    ]
    ax.add_patch(  # the ego's opaque with a heavier outline; an agent's lets its track show
        Polygon(
            corners,
            closed=True,
            fc=c,
            ec="k",
            lw=0.9 if ego else 0.4,
            alpha=1.0 if ego else 0.75,
            zorder=zorder,
        )
    )


def draw_speed(ax: Any, bars: Any, trace: TraceFile, *, scales: Scales | None = None) -> None:
    """Speed over time on ``ax``, the trigger and strategy bars on ``bars``; ``scales``: the
    time and speed range shared with other panels (None: this trace's own)."""
    sc = scales or scales_of([trace])
    path = trace.ego_path()
    ts = [t for t, _ in path]
    v = [g["speed_mps"] for _, g in path]
    ax.plot(ts, v, c="k", lw=1.2, label="ego speed")
    cmd = [(t["t_s"], t["cmd"]["speed_mps"]) for t in trace.ticks if t["cmd"]]
    if cmd:
        ax.plot([c[0] for c in cmd], [c[1] for c in cmd], c="#888888", lw=0.7, label="command")
    ax.set_ylabel("speed (m/s)")
    low = min([0.0, *v, *(c[1] for c in cmd)])
    ax.set_ylim(low, 1.05 * sc.v_max_mps)  # below 0 only when the robot backed up
    if low < 0.0:
        ax.axhline(0.0, c="#bbbbbb", lw=0.6)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(_title(trace), fontsize=9)
    all_t = [t["t_s"] for t in trace.ticks]
    dt = _dt(trace)
    trig = _spans(all_t, [t["trigger_filtered"] for t in trace.ticks], dt)
    bars.broken_barh([(s, w) for s, w, _ in trig], (1.1, 0.8), fc=TRIGGER_COLOUR)
    if not trig:  # a method that never triggers (RDA), or an episode without an anomaly
        bars.text(
            0.5,
            1.5,
            "no trigger",
            transform=bars.get_yaxis_transform(),
            fontsize=7,
            ha="center",
            va="center",
            color="#777777",
        )
    if all_t:  # nominal underneath: where no strategy is active
        bars.broken_barh([(0.0, all_t[-1] + dt)], (0.1, 0.8), fc=NOMINAL_COLOUR)
    for s, w, name in _spans(all_t, [t["strategy"] for t in trace.ticks], dt):
        bars.broken_barh([(s, w)], (0.1, 0.8), fc=STRATEGY_COLOURS.get(name, "k"))
    from matplotlib.patches import Patch

    handles = [
        Patch(fc=TRIGGER_COLOUR, label="trigger (filtered)"),
        Patch(fc=NOMINAL_COLOUR, label="nominal"),
    ] + [Patch(fc=c, label=name) for name, c in STRATEGY_COLOURS.items()]
    bars.set_yticks([0.5, 1.5], ["strategy", "trigger"])
    bars.set_ylim(0, 2)
    bars.set_xlabel("sim time (s)")
    bars.legend(handles=handles, fontsize=6, ncol=8, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    ax.set_xlim(0, sc.t_end_s)
    bars.set_xlim(0, sc.t_end_s)


def _data_aspect(ax: Any) -> float:
    """Height over width of what an equal-aspect axis shows."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    return (y1 - y0) / max(x1 - x0, 1e-9)


def _share_extent(axes: Sequence[Any]) -> None:
    """One map extent for maps side by side: the union of what each one holds."""
    boxes = [a.dataLim for a in axes]
    xlim = (min(b.x0 for b in boxes), max(b.x1 for b in boxes))
    ylim = (min(b.y0 for b in boxes), max(b.y1 for b in boxes))
    pad = 0.02 * max(xlim[1] - xlim[0], ylim[1] - ylim[0])
    for a in axes:
        a.set_xlim(xlim[0] - pad, xlim[1] + pad)
        a.set_ylim(ylim[0] - pad, ylim[1] + pad)


def plot_bev(trace: TraceFile, path: Path) -> Path:
    with _figure(12, 3.8) as fig:
        ax = fig.add_subplot()
        draw_bev(ax, trace)
        # the map's own aspect (it is drawn to scale) plus room for the title, legend, labels
        fig.set_size_inches(12, min(max(11 * _data_aspect(ax) + 1.5, 2.8), 10))
        fig.tight_layout()
        return _save(fig, path)


def plot_speed(trace: TraceFile, path: Path) -> Path:
    with _figure(9, 4.5) as fig:
        ax, bars = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
        draw_speed(ax, bars, trace)
        fig.tight_layout()
        return _save(fig, path)


@dataclass
class Fig7Axes:
    """The axes :func:`draw_fig7` drew, one per method and row (for a caller or a test)."""

    maps: list[Any]
    speeds: list[Any]
    bars: list[Any]
    scales: Scales


def draw_fig7(fig: Figure, traces: Sequence[TraceFile]) -> Fig7Axes:
    """Methods side by side on ``fig``: map on top, speed, trigger and strategy bars below,
    on shared scales (one time axis, one speed range and colour bar, one map extent) so
    that the columns compare."""
    n = len(traces)
    sc = scales_of(traces)
    gs = fig.add_gridspec(3, n)
    out = Fig7Axes([], [], [], sc)
    mappable = None
    for i, tr in enumerate(traces):
        out.maps.append(fig.add_subplot(gs[0, i]))
        mappable = draw_bev(out.maps[-1], tr, legend_cols=4, scales=sc, colorbar=False)
        first = out.speeds[0] if out.speeds else None
        out.speeds.append(fig.add_subplot(gs[1, i], sharex=first, sharey=first))
        out.bars.append(fig.add_subplot(gs[2, i], sharex=out.speeds[0]))
        draw_speed(out.speeds[-1], out.bars[-1], tr, scales=sc)
    _share_extent(out.maps)
    fig.colorbar(mappable, ax=out.maps, label="ego speed (m/s)", shrink=0.8, aspect=12, pad=0.01)
    # the map row as tall as the tallest map drawn to scale (plus its legend), no taller
    aspect = max(_data_aspect(b) for b in out.maps)
    bev_in = min(max(5.8 * aspect + 1.3, 1.6), 6.0)
    gs.set_height_ratios([bev_in, 3.3, 1.3])
    fig.set_size_inches(6.5 * n, bev_in + 4.6)
    return out


def plot_fig7(traces: Sequence[TraceFile], path: Path) -> Path:
    """:func:`draw_fig7` into a file (the format of its suffix)."""
    with _figure(6.5 * len(traces), 7.0, layout="constrained") as fig:
        draw_fig7(fig, traces)
        return _save(fig, path)


def _grouped(rows: Sequence[dict[str, Any]], group_key: str | None, metrics: list[str], path: Path):
    groups = sorted({r[group_key] for r in rows}, key=_level_order) if group_key else [""]
    with _figure(3.6 * len(metrics), 3.4) as fig:
        axes = fig.subplots(1, len(metrics), squeeze=False)[0]
        _draw_grouped(axes, rows, group_key, groups, metrics)
        fig.tight_layout()
        return _save(fig, path)


def _draw_grouped(axes: Any, rows: Any, group_key: Any, groups: Any, metrics: Any) -> None:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    w = 0.8 / max(len(methods), 1)
    for ax, metric in zip(axes, metrics, strict=True):
        for j, meth in enumerate(methods):
            xs, ys = [], []
            for gi, g in enumerate(groups):
                for r in rows:
                    if r["method"] == meth and (not group_key or r[group_key] == g):
                        val = r.get(metric)
                        if val is not None:
                            xs.append(gi + (j - (len(methods) - 1) / 2) * w)
                            ys.append(val)
            ax.bar(xs, ys, w, label=meth.upper(), color=METHOD_COLOURS.get(meth))
        ax.set_xticks(range(len(groups)), [str(g) for g in groups])
        ax.set_title(metric)
    axes[0].legend(fontsize=7)


def _level_order(level: str) -> int:
    order = ["easy", "medium", "hard"]
    return order.index(level) if level in order else len(order)


def plot_exp2(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    return _grouped(rows, "level", ["srate", "ttc", "ftime", "tlen", "svar"], path)


def plot_exp3(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    return _grouped(rows, None, ["srate", "ftime", "tlen", "svar"], path)
