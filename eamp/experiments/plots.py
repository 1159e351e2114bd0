"""Figures of an episode from its trace (matplotlib, imported inside functions).

- :func:`plot_bev`: bird's-eye view of the road corridor, the agents' tracks, the ego path
  (grey by speed, on top), start and end markers and boxes at the trigger edges (or, with
  none, at the closest approach and the end);
- :func:`plot_speed`: the speed profile with the trigger and the active-strategy bars over
  time and a dashed line at each edge (the paper's Fig. 7 bottom row);
- :func:`plot_fig7`: both for several methods side by side on shared scales (Fig. 7 / 9).

The ``draw_*`` functions take Axes (or a Figure) and data and return what they drew; the
``plot_*`` ones only add the file (:mod:`eamp.experiments.figure`). Colours are
Okabe-Ito's, with hatches, letters and line styles where two would print as the same grey.
The experiments' bar charts are :mod:`eamp.experiments.bars`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eamp.experiments.figure import figure, save_figure
from eamp.experiments.trace import TraceFile

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# Colours from the Okabe-Ito palette (told apart with every common colour-vision deficiency);
# where two of a set have a similar grey, a hatch, a letter or a line style tells them apart
# in print too.
STRATEGY_COLOURS = {
    "cruise": "#56B4E9",  # sky blue
    "follow": "#009E73",  # bluish green
    "yield": "#F0E442",  # yellow
    "nudge": "#CC79A7",  # reddish purple
    "overtake": "#E69F00",  # orange
    "stop": "#D55E00",  # vermillion (the paper's red)
}
STRATEGY_HATCHES = {
    "cruise": "",
    "follow": "///",
    "yield": "...",
    "nudge": "xxx",
    "overtake": "\\\\\\",
    "stop": "",
}
#: a strategy a plug-in adds: grey, its initial in the bar, and named in the legend
OTHER_STRATEGY_COLOUR = "#999999"
CLASS_COLOURS = {
    "car": "#0072B2",  # blue
    "two_wheeler": "#D55E00",  # vermillion
    "pedestrian": "#009E73",  # bluish green
    "unknown": "#E69F00",  # orange
}
CLASS_STYLES = {
    "car": "-",
    "two_wheeler": (0, (4, 1.5)),
    "pedestrian": (0, (1, 1)),
    "unknown": "-.",
}
TRIGGER_COLOUR = "#333333"  # dark grey, not the paper's red: stop is the red here
NOMINAL_COLOUR = "#dddddd"  # no strategy active: the controller's nominal template
EGO_BOX_COLOUR = "#ffffff"  # opaque, black outline: apart from the path and every class
#: the ego path's speed colours: greys (light: slow, black: fast), a hue no class has, and
#: in print still a speed; the path is outlined and drawn over the agents' tracks
EGO_CMAP = ("Greys", 0.3, 1.0)
#: the ego's box in the BEV for a trace that does not say its size (eamp.trace/1)
EGO_BOX_M = (1.6, 0.9)
MAX_EDGE_BOXES = 6  # boxes for the first trigger edges only; more would hide the map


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
    ``t_end_s``), one speed range (``v_min_mps``, below 0 only if a robot backed up, to
    ``v_max_mps``: the colour of the ego path and the speed axis) and, for the maps, one
    extent (None: each map its own)."""

    t_end_s: float
    v_max_mps: float
    v_min_mps: float = 0.0
    xlim: tuple[float, float] | None = None
    ylim: tuple[float, float] | None = None


def _dt(trace: TraceFile) -> float:
    ts = [t["t_s"] for t in trace.ticks]
    return (ts[1] - ts[0]) if len(ts) > 1 else 0.05


def scales_of(traces: Sequence[TraceFile]) -> Scales:
    """The common scales of ``traces``: the latest end (last tick + dt, or the final state),
    and the highest of the routes' speed limits and the speeds driven or commanded (a speed
    above the limit is not clipped)."""
    t_end, v_max, v_min = 0.0, 0.0, 0.0
    for tr in traces:
        if tr.ticks:
            t_end = max(t_end, tr.ticks[-1]["t_s"] + _dt(tr))
        path = tr.ego_path()
        if path:
            t_end = max(t_end, path[-1][0])
        v_max = max([v_max, *(g["speed_mps"] for _, g in path)])
        v_max = max([v_max, *(t["cmd"]["speed_mps"] for t in tr.ticks if t["cmd"])])
        v_min = min([v_min, *(g["speed_mps"] for _, g in path)])
        v_min = min([v_min, *(t["cmd"]["speed_mps"] for t in tr.ticks if t["cmd"])])
        if tr.route is not None and tr.route["points"]:
            v_max = max(v_max, max(p[4] for p in tr.route["points"]))
    return Scales(t_end_s=t_end or 1.0, v_max_mps=v_max or 1.0, v_min_mps=v_min)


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


def _title(trace: TraceFile, short: bool = False) -> str:
    """``METHOD on scenario seed N: outcome``; ``short``: ``METHOD: outcome`` (a column of a
    figure whose title names the scenario and seed)."""
    m = trace.meta
    st = trace.status or {}
    mode = " (realtime)" if m.get("mode") == "realtime" else ""
    method = str(m.get("method", "?")).upper()
    if short:
        return f"{method}{mode}: {st.get('state', '?')}"
    return f"{method} on {m.get('scenario')} seed {m.get('seed')}{mode}: {st.get('state', '?')}"


@dataclass(frozen=True)
class Snapshot:
    """A moment the map draws the ego and the perceived agents at: a rising trigger edge
    (``T1``, ``T2``, ... at its effective time) or, in an episode without one (RDA), the
    closest approach to a perceived agent and the last tick (``S1``, ``S2``)."""

    label: str
    t_s: float
    tick: dict[str, Any]
    why: str  # "edge", "closest", "end"


def snapshots(trace: TraceFile) -> tuple[list[Snapshot], int]:
    """(the snapshots drawn, the number of trigger edges): the first ``MAX_EDGE_BOXES``
    edges, each at the tick nearest its effective time; with no edge the closest approach
    (smallest distance between the ego's and an agent's centre over the ticks) and the last
    tick, so that the map still shows where the agents were."""
    ticks = [t for t in trace.ticks if t["ego"]]
    if not ticks:
        return [], 0
    edges = _edges(trace)
    if edges:
        out = []
        for i, te in enumerate(edges[:MAX_EDGE_BOXES]):
            tk = min(ticks, key=lambda t, te=te: abs(t["t_s"] - te))
            out.append(Snapshot(f"T{i + 1}", te, tk, "edge"))
        return out, len(edges)
    near = [
        (min(math.hypot(o[2] - t["ego"]["x_m"], o[3] - t["ego"]["y_m"]) for o in t["objects"]), t)
        for t in ticks
        if t["objects"]
    ]
    out = []
    if near:
        tk = min(near, key=lambda p: p[0])[1]
        out.append(Snapshot("S1", tk["t_s"], tk, "closest"))
    if not out or out[0].tick is not ticks[-1]:
        out.append(Snapshot(f"S{len(out) + 1}", ticks[-1]["t_s"], ticks[-1], "end"))
    return out, 0


def _final(trace: TraceFile) -> tuple[float, dict[str, Any], str] | None:
    """(time, ego, outcome) where the episode ended: the status's final state."""
    path = trace.ego_path()
    if not path:
        return None
    t, g = path[-1]
    return t, g, str((trace.status or {}).get("state", "?"))


#: the final state's marker by outcome: (marker, colour, size, filled)
FINAL_MARKERS = {
    "collision": ("x", "#e41a1c", 9.0, True),
    "success": ("*", "#000000", 9.0, True),
    "timeout": ("s", "#000000", 6.0, False),
}
OTHER_FINAL = ("s", "#777777", 6.0, False)


def _final_marker(ax: Any, x: float, y: float, state: str, zorder: float = 9) -> Any:
    marker, c, ms, filled = FINAL_MARKERS.get(state, OTHER_FINAL)
    return ax.plot(
        [x],
        [y],
        ls="none",
        c=c,
        marker=marker,
        ms=ms,
        mew=2.2 if marker == "x" else 0.8,
        mec=c if marker == "x" else "k",
        mfc=c if filled else "white",
        zorder=zorder,
        clip_on=False,  # at the end of the time axis: whole, not halved
        label=f"end: {state}",
    )[0]


def _halo(width: float = 2.0) -> list[Any]:
    from matplotlib import patheffects

    return [patheffects.withStroke(linewidth=width, foreground="white")]


def draw_bev(
    ax: Any,
    trace: TraceFile,
    legend_cols: int | None = None,
    *,
    scales: Scales | None = None,
    colorbar: bool = True,
    legend: bool = True,
    title: str | None = None,
) -> tuple[Any, list[Any]]:
    """The map of one episode on ``ax``: road, route, agents' tracks, the ego path (grey by
    speed, on top), start and end markers and the boxes at the snapshots. Returns the ego
    path's colour mapping (for a shared colour bar) and the legend's handles (for a shared
    legend). ``legend_cols``: the legend's columns (None: one row); ``scales``: the speed
    colours and map extent shared with other panels (None: this trace's own); ``legend``:
    a legend above the map; ``title``: instead of the full one."""
    import numpy as np
    from matplotlib import patheffects
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    sc = scales or scales_of([trace])
    mappable = ScalarMappable(norm=Normalize(0.0, sc.v_max_mps), cmap=_ego_cmap())
    outline = [patheffects.Stroke(linewidth=3.4, foreground="k"), patheffects.Normal()]
    handles: list[Any] = []
    if trace.route is not None:
        pts = np.asarray(trace.route["points"], dtype=float)
        xy = pts[:, :2]
        d = np.gradient(xy, axis=0)
        n = np.stack([-d[:, 1], d[:, 0]], axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        left = xy + n * pts[:, 2:3]
        right = xy - n * pts[:, 3:4]
        ax.add_patch(
            Polygon(np.vstack([left, right[::-1]]), closed=True, fc="#ececec", ec="#999999")
        )
        handles += ax.plot(xy[:, 0], xy[:, 1], ls="--", lw=0.8, c="#777777", label="route")
    cls_of = {o[0]: o[1] for tk in trace.ticks for o in tk["objects"]}
    for oid, segs in _tracks(trace).items():  # thin, under the ego path
        c = CLASS_COLOURS.get(cls_of[oid], "k")
        for seg in segs:
            arr = np.asarray([(p[1], p[2]) for p in seg])
            ax.plot(
                arr[:, 0],
                arr[:, 1],
                ls=CLASS_STYLES.get(cls_of[oid], "-"),
                lw=0.8,
                alpha=0.75,
                c=c,
                zorder=3,
                marker=None if len(seg) > 1 else ".",
                ms=2,
            )
    handles.append(Line2D([], [], c="#777777", lw=2.2, path_effects=outline, label="ego path"))
    handles += [
        Line2D([], [], c=c, ls=CLASS_STYLES[cls], lw=1.0, label=cls.replace("_", "-"))
        for cls, c in CLASS_COLOURS.items()
    ]
    ego = [(g["x_m"], g["y_m"], g["speed_mps"]) for _, g in trace.ego_path()]
    if len(ego) >= 2:
        e = np.asarray(ego)
        segs = np.stack([e[:-1, :2], e[1:, :2]], axis=1)
        lc = LineCollection(
            segs, cmap=mappable.cmap, norm=mappable.norm, lw=2.2, zorder=4, capstyle="round"
        )
        lc.set_path_effects(outline)
        lc.set_array(e[:-1, 2])
        ax.add_collection(lc)
    if ego:
        handles += ax.plot(
            [ego[0][0]],
            [ego[0][1]],
            ls="none",
            marker="o",
            ms=5,
            mfc="white",
            mec="k",
            mew=1.0,
            zorder=8,
            label="start",
        )
    end = _final(trace)
    if end is not None:
        t_end, g_end, state = end
        handles.append(_final_marker(ax, g_end["x_m"], g_end["y_m"], state))
        ax.annotate(
            f"{state} {t_end:.1f} s",
            (g_end["x_m"], g_end["y_m"]),
            xytext=(6, 6),
            textcoords="offset points",
            fontsize=6.5,
            path_effects=_halo(),
            zorder=9,
        )
    if colorbar:
        from mpl_toolkits.axes_grid1 import make_axes_locatable

        cax = make_axes_locatable(ax).append_axes("right", size="1.5%", pad=0.08)
        ax.figure.colorbar(mappable, cax=cax, label="ego speed (m/s)")
    shots, n_edges = snapshots(trace)
    size = (
        trace.meta.get("ego_length_m", EGO_BOX_M[0]),
        trace.meta.get("ego_width_m", EGO_BOX_M[1]),
    )
    for i, snap in enumerate(shots):
        num = snap.label[1:]
        for o in snap.tick["objects"]:  # each box numbered by its snapshot
            _box(ax, o[2], o[3], o[4], o[5], o[6], CLASS_COLOURS.get(o[1], "k"))
            ax.text(
                o[2],
                o[3],
                num,
                fontsize=5.5,
                ha="center",
                va="center",
                path_effects=_halo(1.5),
                zorder=7,
            )
        g = snap.tick["ego"]
        _box(ax, g["x_m"], g["y_m"], g["yaw_rad"], *size, EGO_BOX_COLOUR, zorder=6, ego=True)
        ax.annotate(  # off the path, above and below in turn, with a leader line
            f"{snap.label} {snap.t_s:.1f} s",
            (g["x_m"], g["y_m"]),
            xytext=(0, 16 if i % 2 == 0 else -16),
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=6.5,
            path_effects=_halo(),
            arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "k", "shrinkA": 0, "shrinkB": 3},
            zorder=8,
        )
    if shots:
        if n_edges:
            shown = len(shots)
            what = f"first {shown} of {n_edges}" if n_edges > shown else f"{shown}"
            ego_label = f"ego at trigger edge Tk ({what})"
        else:
            ego_label = "ego at S1 closest approach, S2 last tick (no trigger)"
            if len(shots) == 1:
                ego_label = "ego at S1, the last tick (no trigger)"
        handles += [
            Patch(fc=EGO_BOX_COLOUR, ec="k", lw=0.9, label=ego_label),
            Patch(fc="none", ec="k", lw=0.5, label="agents there (numbered k, colour: class)"),
        ]
    ax.set_aspect("equal")
    ax.autoscale_view()
    if sc.xlim is not None:
        ax.set_xlim(*sc.xlim)
    if sc.ylim is not None:
        ax.set_ylim(*sc.ylim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    rows = 0
    if legend:
        cols = legend_cols or len(handles)
        ax.legend(
            handles=handles,
            ncol=cols,
            loc="lower center",
            bbox_to_anchor=(0.5, 1.0),
            frameon=False,
            fontsize=6.5,
        )
        rows = math.ceil(len(handles) / cols)
    ax.set_title(title or _title(trace), fontsize=8, pad=6 + 12 * rows)  # above the legend
    return mappable, handles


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


def draw_speed(
    ax: Any,
    bars: Any,
    trace: TraceFile,
    *,
    scales: Scales | None = None,
    legend: bool = True,
    title: str | None = "",
) -> list[Any]:
    """Speed over time on ``ax`` (the command as the step it is held for a tick), the
    trigger and strategy bars on ``bars``, a dashed line at each snapshot of the map (T1..Tn
    or S1, S2, same labels) and the end marker. Returns the legend's handles; ``scales``:
    the time and speed range shared with other panels (None: this trace's own);
    ``legend``: one legend above the speed axes; ``title``: "" for the full one, None for
    none."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    sc = scales or scales_of([trace])
    path = trace.ego_path()
    ts = [t for t, _ in path]
    v = [g["speed_mps"] for _, g in path]
    handles = ax.plot(ts, v, c="k", lw=1.2, zorder=3, label="ego speed")
    cmd = [(t["t_s"], t["cmd"]["speed_mps"]) for t in trace.ticks if t["cmd"]]
    if cmd:
        handles += ax.plot(
            [c[0] for c in cmd],
            [c[1] for c in cmd],
            c="#999999",
            lw=0.8,
            zorder=2,
            drawstyle="steps-post",
            label="command",
        )
    ax.set_ylabel("speed (m/s)")
    # below 0 only when a robot backed up; the same for every panel that shares the axis
    low = min([sc.v_min_mps, *v, *(c[1] for c in cmd)])
    ax.set_ylim(low, 1.05 * sc.v_max_mps)
    if low < 0.0:
        ax.axhline(0.0, c="#bbbbbb", lw=0.6)
    end = _final(trace)
    if end is not None:
        _final_marker(ax, end[0], end[1]["speed_mps"], end[2])
    edges = _edges(trace)  # every edge is marked here (the map has boxes at the first few)
    marks = (
        [(f"T{i + 1}", t) for i, t in enumerate(edges)]
        if edges
        else [(s.label, s.t_s) for s in snapshots(trace)[0]]
    )
    for label, t in marks:
        for a in (ax, bars):
            a.axvline(t, ls="--", lw=0.6, c="#555555", zorder=1.5)
        ax.text(
            t,
            1.0,
            label,
            transform=ax.get_xaxis_transform(),
            fontsize=6,
            ha="center",
            va="bottom",
            clip_on=False,
        )
    if marks:
        what = "trigger edge Tk" if edges else "snapshot Sk of the map"
        handles.append(Line2D([], [], ls="--", lw=0.6, c="#555555", label=what))
    if title is not None:
        ax.set_title(title or _title(trace), fontsize=8, pad=10)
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
            fontsize=6.5,
            ha="center",
            va="center",
            color="#777777",
        )
    if all_t:  # nominal underneath: where no strategy is active
        bars.broken_barh([(0.0, all_t[-1] + dt)], (0.1, 0.8), fc=NOMINAL_COLOUR)
    names = dict.fromkeys(STRATEGY_COLOURS)
    for s, w, name in _spans(all_t, [t["strategy"] for t in trace.ticks], dt):
        names[name] = None  # (a plug-in's strategy too)
        bars.broken_barh([(s, w)], (0.1, 0.8), **_strategy_style(name))
        if w >= 0.03 * sc.t_end_s:  # its initial, where the bar is wide enough to hold it
            bars.text(
                s + w / 2,
                0.5,
                name[:1].upper(),
                fontsize=6,
                ha="center",
                va="center",
                path_effects=_halo(1.5),
            )
    handles += [
        Patch(fc=TRIGGER_COLOUR, label="trigger (filtered)"),
        Patch(fc=NOMINAL_COLOUR, label="nominal"),
    ] + [Patch(**_strategy_style(name), label=f"{name[:1].upper()} {name}") for name in names]
    bars.set_yticks([0.5, 1.5], ["strategy", "trigger"])
    bars.set_ylim(0, 2)
    bars.set_xlabel("sim time (s)")
    ax.set_xlim(0, sc.t_end_s)
    bars.set_xlim(0, sc.t_end_s)
    ax.tick_params(labelbottom=False)
    if legend:
        ax.legend(
            handles=handles,
            ncol=6,
            loc="lower center",
            bbox_to_anchor=(0.5, 1.0 if title is None else 1.12),
            frameon=False,
            fontsize=6.5,
        )
    return handles


def _strategy_style(name: str) -> dict[str, Any]:
    """A strategy's bar: its colour and hatch (a plug-in's strategy grey, no hatch)."""
    return {
        "fc": STRATEGY_COLOURS.get(name, OTHER_STRATEGY_COLOUR),
        "hatch": STRATEGY_HATCHES.get(name, ""),
        "ec": "#333333",
        "lw": 0.0,
    }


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
    """:func:`draw_bev` into a file (the format of its suffix), as tall as the map needs."""
    with figure(12, 3.8) as fig:
        ax = fig.add_subplot()
        draw_bev(ax, trace, legend_cols=7)
        # the map's own aspect (it is drawn to scale) plus room for the title, legend, labels
        fig.set_size_inches(12, min(max(11 * _data_aspect(ax) + 1.8, 2.8), 10))
        fig.tight_layout()
        return save_figure(fig, path)


def plot_speed(trace: TraceFile, path: Path) -> Path:
    """:func:`draw_speed` into a file (the format of its suffix)."""
    with figure(9, 4.5, layout="constrained") as fig:
        ax, bars = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
        draw_speed(ax, bars, trace)
        return save_figure(fig, path)


@dataclass
class Fig7Axes:
    """The axes :func:`draw_fig7` drew, one per method and row (for a caller or a test)."""

    maps: list[Any]
    speeds: list[Any]
    bars: list[Any]
    scales: Scales
    legend: Any = None


def _common_title(traces: Sequence[TraceFile]) -> str | None:
    """``scenario seed N`` when every trace is of the same one (else None: each its own)."""
    keys = {(tr.meta.get("scenario"), tr.meta.get("seed")) for tr in traces}
    if len(keys) != 1:
        return None
    scenario, seed = next(iter(keys))
    return f"{scenario}, seed {seed}"


def draw_fig7(fig: Figure, traces: Sequence[TraceFile]) -> Fig7Axes:
    """Methods side by side on ``fig``: map on top, speed, trigger and strategy bars below,
    on shared scales (one time axis, one speed range and colour bar, one map extent) so
    that the columns compare, with one legend for the figure above them all."""
    n = len(traces)
    sc = scales_of(traces)
    gs = fig.add_gridspec(3, n)
    out = Fig7Axes([], [], [], sc)
    common = _common_title(traces)
    mappable = None
    handles: dict[str, Any] = {}
    for i, tr in enumerate(traces):
        out.maps.append(fig.add_subplot(gs[0, i]))
        title = _title(tr, short=True) if common else _title(tr)
        mappable, hs = draw_bev(
            out.maps[-1], tr, scales=sc, colorbar=False, legend=False, title=title
        )
        first = out.speeds[0] if out.speeds else None
        out.speeds.append(fig.add_subplot(gs[1, i], sharex=first, sharey=first))
        out.bars.append(fig.add_subplot(gs[2, i], sharex=out.speeds[0]))
        hs += draw_speed(out.speeds[-1], out.bars[-1], tr, scales=sc, legend=False, title=None)
        for h in hs:  # one entry per label (the first trace's wording of it)
            key = h.get_label()
            if key.startswith("ego at") or key.startswith("agents there"):
                key = key.split(" (")[0].split(" T")[0].split(" S")[0]
            handles.setdefault(key, h)
    _share_extent(out.maps)
    fig.colorbar(mappable, ax=out.maps, label="ego speed (m/s)", shrink=0.9, aspect=10, pad=0.01)
    if common:
        fig.suptitle(common, fontsize=9)
    out.legend = fig.legend(
        handles=list(handles.values()),
        loc="outside lower center",
        ncol=min(len(handles), 7),
        frameon=False,
        fontsize=6.5,
    )
    # the map row as tall as the tallest map drawn to scale, no taller
    aspect = max(_data_aspect(b) for b in out.maps)
    bev_in = min(max(5.8 * aspect + 0.8, 1.2), 6.0)
    gs.set_height_ratios([bev_in, 3.0, 1.2])
    fig.set_size_inches(6.5 * n, bev_in + 5.2)
    return out


def plot_fig7(traces: Sequence[TraceFile], path: Path) -> Path:
    """:func:`draw_fig7` into a file (the format of its suffix)."""
    with figure(6.5 * len(traces), 7.0, layout="constrained") as fig:
        draw_fig7(fig, traces)
        return save_figure(fig, path)
