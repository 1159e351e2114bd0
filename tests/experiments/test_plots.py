"""The figures drawn from traces and rows: what they show matches the data, and drawing
them leaves the process's matplotlib state as it was (pure: no bus, synthetic traces built
with the real :class:`Trace`)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import pytest

from eamp.experiments import bars, plots
from eamp.experiments.run import write_plots
from eamp.experiments.trace import Trace, TraceFile, load_trace
from shared.messages import (
    ControlCommand,
    EgoState,
    EpisodeStatus,
    ObjectClass,
    ObjectList,
    Strategy,
    TrackedObject,
    TriggerEvent,
)

DT = 0.05


def synthetic(
    tmp_path: Path,
    name: str = "eamp",
    ticks: int = 40,
    on: tuple[tuple[int, bool], ...] = ((5, True), (12, False), (20, True)),
    strategy: dict[int, Strategy] | None = None,
    gone: tuple[int, ...] = (),
    state: str = "success",
    car_vx: float = 1.5,
    speed0: float = 2.0,
) -> TraceFile:
    """A written and read-back trace: the ego at 2 m/s along x, a car ahead (not perceived
    at the ticks in ``gone``), the trigger events in ``on`` (tick, filtered bit)."""
    strategy = strategy if strategy is not None else {k: Strategy.FOLLOW for k in range(8, 25)}
    tr = Trace(meta={"scenario": "s", "seed": 1, "method": name})
    for k in range(ticks):
        t = k * DT
        tr.egos[k] = EgoState(
            sim_time_s=t, tick=k, x_m=2.0 * t, y_m=0.0, yaw_rad=0.0, speed_mps=speed0 + 0.01 * k
        )
        car = TrackedObject(
            id=7,
            cls=ObjectClass.CAR,
            x_m=10.0 + car_vx * t,
            y_m=0.5,
            yaw_rad=0.0,
            vx_mps=car_vx,
            vy_mps=0.0,
            length_m=4.0,
            width_m=1.8,
            confidence=0.9,
        )
        tr.objects[k] = ObjectList(sim_time_s=t, tick=k, objects=[] if k in gone else [car])
        tr.commands[k] = ControlCommand(
            sim_time_s=t, tick=k, speed_mps=2.0, steer_rad=0.0, active_strategy=strategy.get(k)
        )
    for k, bit in on:
        tr.triggers.append(
            TriggerEvent(
                sim_time_s=k * DT, eval_id=k, raw=bit, filtered=bit, policy="p", latency_ms=0.0
            )
        )
    final = EgoState(
        sim_time_s=ticks * DT, tick=ticks, x_m=2.0 * ticks * DT, y_m=0.0, yaw_rad=0.0, speed_mps=0
    )
    tr.status = EpisodeStatus(
        sim_time_s=ticks * DT,
        episode_id="e",
        scenario="s",
        seed=1,
        tick=ticks,
        state=state,
        ego=final,
    )
    return load_trace(tr.write_jsonl(tmp_path / f"{name}.jsonl"))


def test_drawing_leaves_the_backend_and_pyplot_as_they_were(tmp_path: Path) -> None:
    """A notebook on another backend stays on it; no figure is left in pyplot's list."""
    import matplotlib.pyplot as plt

    old = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        tf = synthetic(tmp_path)
        plots.plot_bev(tf, tmp_path / "bev.png")
        plots.plot_speed(tf, tmp_path / "speed.png")
        plots.plot_fig7([tf, synthetic(tmp_path, "rda", on=())], tmp_path / "fig7.png")
        assert matplotlib.get_backend() == "svg"
        assert plt.get_fignums() == []
    finally:
        matplotlib.use(old)


def test_the_format_is_the_suffix(tmp_path: Path) -> None:
    tf = synthetic(tmp_path)
    assert plots.plot_speed(tf, tmp_path / "s.pdf").read_bytes().startswith(b"%PDF")
    assert plots.plot_bev(tf, tmp_path / "b.svg").read_text().lstrip().startswith("<?xml")
    assert plots.plot_fig7([tf], tmp_path / "f.png").read_bytes().startswith(b"\x89PNG")
    with pytest.raises(ValueError, match="no figure format 'xyz'"):
        plots.plot_bev(tf, tmp_path / "b.xyz")


def test_a_figure_that_fails_is_a_warning_after_the_metrics(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``eamp run``: the episode's files are written by then; the figure error is one line."""
    import matplotlib.pyplot as plt

    synthetic(tmp_path)

    def broken(ax: object, bars: object, trace: object) -> None:
        raise RuntimeError("no room\nfor the legend")

    monkeypatch.setattr(plots, "draw_speed", broken)
    written, why = write_plots(tmp_path / "eamp.jsonl", tmp_path)
    assert written == [str(tmp_path / "bev.png")] and why == "RuntimeError: no room"
    assert plt.get_fignums() == []
    (tmp_path / "bad.jsonl").write_text("{}\n")
    written, why = write_plots(tmp_path / "bad.jsonl", tmp_path)
    assert written == [] and why is not None and why.startswith("TraceError")


def _new_figure() -> object:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def test_panels_side_by_side_share_time_speed_and_map_scales(tmp_path: Path) -> None:
    """A shorter episode ends early on the common time axis, not stretched to the width;
    the same colour is the same speed in every map; every map shows the same extent."""
    from matplotlib.collections import LineCollection

    long = synthetic(tmp_path, "rda", ticks=60, on=())
    short = synthetic(tmp_path, "eamp", ticks=30)
    axes = plots.draw_fig7(_new_figure(), [long, short])
    end = 60 * DT  # the longer episode's last tick + dt (= its final state)
    assert axes.scales.t_end_s == pytest.approx(end)
    for ax in axes.speeds + axes.bars:
        assert ax.get_xlim() == pytest.approx((0.0, end))
    assert axes.speeds[0].get_ylim() == axes.speeds[1].get_ylim()
    assert axes.maps[0].get_xlim() == axes.maps[1].get_xlim()
    assert axes.maps[0].get_ylim() == axes.maps[1].get_ylim()
    top = 2.0 + 0.01 * 59  # the fastest speed driven, in either trace (no route here)
    norms = [
        (c.norm.vmin, c.norm.vmax)
        for ax in axes.maps
        for c in ax.collections
        if isinstance(c, LineCollection) and c.get_array() is not None
    ]
    assert norms == [(0.0, pytest.approx(top))] * 2


@pytest.mark.parametrize("backing_first", [True, False])
def test_a_robot_that_backed_up_is_below_zero_in_every_panel(
    backing_first: bool, tmp_path: Path
) -> None:
    """The panels share the speed axis: a negative speed of one method is shown whichever
    panel it is drawn in (the last panel's own limits used to win), with the zero line."""
    backing = synthetic(tmp_path, "pcs", ticks=30, speed0=-0.5)
    forward = synthetic(tmp_path, "eamp", ticks=30)
    order = [backing, forward] if backing_first else [forward, backing]
    axes = plots.draw_fig7(_new_figure(), order)
    for ax in axes.speeds:
        assert ax.get_ylim()[0] == pytest.approx(-0.5)
        assert any(list(ln.get_ydata()) == [0.0, 0.0] for ln in ax.lines)


def test_a_track_is_cut_where_the_agent_was_not_perceived_for_more_than_two_ticks(
    tmp_path: Path,
) -> None:
    one = plots._tracks(synthetic(tmp_path, "a", ticks=20, gone=(10,)))  # 2 dt: one line
    assert [len(seg) for seg in one[7]] == [19]
    three = plots._tracks(synthetic(tmp_path, "b", ticks=20, gone=(10, 11, 12)))
    assert [[round(p[0], 2) for p in (seg[0], seg[-1])] for seg in three[7]] == [
        [0.0, 0.45],
        [0.65, 0.95],
    ]


def test_the_ego_path_is_drawn_over_the_agent_tracks(tmp_path: Path) -> None:
    from matplotlib.collections import LineCollection

    fig = _new_figure()
    ax = fig.add_subplot()
    plots.draw_bev(ax, synthetic(tmp_path, gone=(10, 11, 12)))
    (ego,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    tracks = [ln for ln in ax.lines if len(ln.get_xdata()) > 1 and ln.get_linestyle() == "-"]
    assert len(tracks) == 2  # the car's track, in two pieces at its gap
    assert all(ego.get_zorder() > ln.get_zorder() for ln in tracks)


def _overlaps(a: object, b: object) -> bool:
    return a.get_window_extent().overlaps(b.get_window_extent())  # type: ignore[attr-defined]


def test_legends_are_outside_the_data(tmp_path: Path) -> None:
    tf = synthetic(tmp_path)
    fig = _new_figure()
    ax, bars = fig.subplots(2, 1)
    plots.draw_speed(ax, bars, tf)
    fig.canvas.draw()
    assert not _overlaps(ax.get_legend(), ax) and not _overlaps(ax.get_legend(), bars)
    fig = _new_figure()
    ax = fig.add_subplot()
    plots.draw_bev(ax, tf, legend_cols=4)
    fig.canvas.draw()
    assert not _overlaps(ax.get_legend(), ax)
    fig = _new_figure()
    axes = plots.draw_fig7(fig, [tf, synthetic(tmp_path, "rda", on=())])
    fig.canvas.draw()
    for a in axes.maps + axes.speeds + axes.bars:
        assert a.get_legend() is None and not _overlaps(axes.legend, a)


def test_the_speed_plot_marks_every_edge_as_the_map_labels_it(tmp_path: Path) -> None:
    """Dashed lines at T1..Tn, at the edges' effective times; the map's boxes carry the
    same labels, each agent box its edge's number."""
    tf = synthetic(tmp_path, on=((5, True), (12, False), (20, True), (22, True)))
    fig = _new_figure()
    ax, bars = fig.subplots(2, 1)
    plots.draw_speed(ax, bars, tf)
    dashed = [ln.get_xdata()[0] for ln in ax.lines if ln.get_linestyle() == "--"]
    assert dashed == pytest.approx([5 * DT, 20 * DT])  # 22 repeats the on bit: no edge
    assert [t.get_text() for t in ax.texts] == ["T1", "T2"]
    m = fig.add_subplot()
    plots.draw_bev(m, tf)
    labels = [t.get_text() for t in m.texts]
    assert [x for x in labels if x.startswith("T")] == ["T1 0.2 s", "T2 1.0 s"]
    assert labels.count("1") == labels.count("2") == 1  # the car's box at each edge


def test_without_an_edge_the_map_shows_the_closest_approach_and_the_end(tmp_path: Path) -> None:
    tf = synthetic(tmp_path, "rda", ticks=30, on=(), car_vx=3.0)  # pulls away: closest at 0
    shots, n_edges = plots.snapshots(tf)
    assert n_edges == 0
    assert [(s.label, s.why, s.tick["tick"]) for s in shots] == [
        ("S1", "closest", 0),
        ("S2", "end", 29),
    ]
    fig = _new_figure()
    ax, bars = fig.subplots(2, 1)
    plots.draw_speed(ax, bars, tf)
    assert [t.get_text() for t in ax.texts] == ["S1", "S2"]


def test_a_collision_ends_in_a_red_x_where_the_robot_stopped(tmp_path: Path) -> None:
    tf = synthetic(tmp_path, ticks=20, state="collision")
    fig = _new_figure()
    m = fig.add_subplot(3, 1, 1)
    plots.draw_bev(m, tf)
    ax, bars = fig.add_subplot(3, 1, 2), fig.add_subplot(3, 1, 3)
    plots.draw_speed(ax, bars, tf)
    for a, xy in ((m, (2.0 * 20 * DT, 0.0)), (ax, (20 * DT, 0.0))):
        (x,) = [ln for ln in a.lines if ln.get_marker() == "x"]
        assert x.get_color() == plots.FINAL_MARKERS["collision"][1]
        assert (x.get_xdata()[0], x.get_ydata()[0]) == pytest.approx(xy)


def _grey(colour: str) -> float:
    from matplotlib.colors import to_rgb

    r, g, b = to_rgb(colour)
    return 0.299 * r + 0.587 * g + 0.114 * b


@pytest.mark.parametrize(
    ("colours", "marks"),
    [
        (plots.STRATEGY_COLOURS, plots.STRATEGY_HATCHES),
        (bars.METHOD_COLOURS, bars.METHOD_HATCHES),
        (plots.CLASS_COLOURS, plots.CLASS_STYLES),
    ],
)
def test_two_entries_of_similar_grey_differ_in_hatch_or_line_style(
    colours: dict[str, str], marks: dict[str, object]
) -> None:
    """In print (greyscale) a set stays readable: colours closer than 0.12 in grey have
    different hatches (bars) or line styles (tracks); every colour is distinct."""
    assert len(set(colours.values())) == len(colours) and set(marks) == set(colours)
    names = list(colours)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if abs(_grey(colours[a]) - _grey(colours[b])) < 0.12:
                assert marks[a] != marks[b], (a, b)


def test_a_strategy_bar_carries_its_hatch_and_initial(tmp_path: Path) -> None:
    tf = synthetic(tmp_path, strategy={k: Strategy.OVERTAKE for k in range(10, 30)})
    fig = _new_figure()
    ax, bars = fig.subplots(2, 1)
    plots.draw_speed(ax, bars, tf)
    hatched = [c for c in bars.collections if c.get_hatch()]
    assert [c.get_hatch() for c in hatched] == [plots.STRATEGY_HATCHES["overtake"]]
    assert [t.get_text() for t in bars.texts] == ["O"]


def test_spans_merge_equal_ticks_and_the_last_runs_to_the_final_tick_plus_dt() -> None:
    ts = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    got = plots._spans(ts, [None, "a", "a", "b", None, "c"], 0.1)
    assert [(round(s, 6), round(w, 6), v) for s, w, v in got] == [
        (0.1, 0.2, "a"),  # two ticks merged
        (0.3, 0.1, "b"),  # a straight change of value starts a new span
        (0.5, 0.1, "c"),  # the last tick holds for its dt
    ]
    assert plots._spans(ts, [False] * 6, 0.1) == [] and plots._spans([], [], 0.1) == []
    assert plots._spans(ts, [True] * 6, 0.1) == [(0.0, pytest.approx(0.6), True)]


def _extents(bars: object, y0: float) -> list[tuple[float, float]]:
    """(start, end) of the bars drawn in the row starting at height ``y0``."""
    out = []
    for coll in bars.collections:  # type: ignore[attr-defined]
        for p in coll.get_paths():
            e = p.get_extents()
            if abs(e.y0 - y0) < 1e-9 and e.width > 0:
                out.append((round(e.x0, 6), round(e.x1, 6)))
    return sorted(out)


def test_the_bars_span_the_ticks_where_the_bit_or_strategy_is_in_force(tmp_path: Path) -> None:
    strategy = {k: Strategy.FOLLOW for k in range(8, 15)}
    strategy.update({k: Strategy.STOP for k in range(15, 40)})
    tf = synthetic(tmp_path, ticks=40, strategy=strategy)  # trigger on 5-11 and from 20
    fig = _new_figure()
    ax, bars = fig.subplots(2, 1)
    plots.draw_speed(ax, bars, tf)
    assert _extents(bars, 1.1) == [(0.25, 0.6), (1.0, 2.0)]  # to the last tick + dt
    strat = _extents(bars, 0.1)
    assert strat[0] == (0.0, 2.0)  # nominal underneath, the whole episode
    assert strat[1:] == [(0.4, 0.75), (0.75, 2.0)]


def test_the_edges_are_the_worlds_count_of_triggers(tmp_path: Path) -> None:
    """The T labels are metrics.triggers' rising edges (the world's own function), also with
    events out of order and a repeated on bit; every edge gets its dashed line."""
    from services.world.metrics import TriggerSample, rising_edges

    on = ((30, True), (2, True), (8, False), (4, True), (12, True), (16, False), (20, True))
    tf = synthetic(tmp_path, ticks=40, on=on)
    samples = [TriggerSample(ev["effective_s"], ev["filtered"]) for ev in tf.triggers]
    assert plots._edges(tf) == pytest.approx(rising_edges(samples))
    assert len(plots._edges(tf)) == 3
    fig = _new_figure()
    ax, bars = fig.subplots(2, 1)
    plots.draw_speed(ax, bars, tf)
    assert len([ln for ln in bars.lines if ln.get_linestyle() == "--"]) == 3
