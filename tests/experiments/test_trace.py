"""Traces written and read back, and the figures drawn from them (pure: no bus)."""

from __future__ import annotations

import json
from pathlib import Path

from eamp.experiments.plots import plot_bev, plot_fig7, plot_speed
from eamp.experiments.trace import Trace, load_trace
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


def _trace(triggers: bool = True) -> Trace:
    tr = Trace(meta={"scenario": "s", "seed": 1, "method": "eamp"})
    for k in range(6):
        t = k * DT
        tr.egos[k] = EgoState(
            sim_time_s=t,
            tick=k,
            x_m=2.0 * t,
            y_m=0.0,
            yaw_rad=0.0,
            speed_mps=2.0,
            length_m=2.2,
            width_m=1.1,
        )
        car = TrackedObject(
            id=7,
            cls=ObjectClass.CAR,
            x_m=10.0 + 1.5 * t,
            y_m=0.0,
            yaw_rad=0.0,
            vx_mps=1.5,
            vy_mps=-0.25,
            length_m=4.0,
            width_m=1.8,
            confidence=0.9,
        )
        tr.objects[k] = ObjectList(sim_time_s=t, tick=k, objects=[car])
        strategy = Strategy.FOLLOW if k >= 3 else None
        tr.commands[k] = ControlCommand(
            sim_time_s=t, tick=k, speed_mps=2.0, steer_rad=0.0, active_strategy=strategy
        )
    if triggers:  # evaluated at ticks 2 and 0 (out of order, as after a restart), on at 2
        for k, on in ((2, True), (0, False)):
            tr.triggers.append(
                TriggerEvent(
                    sim_time_s=k * DT,
                    eval_id=k,
                    raw=on,
                    filtered=on,
                    policy="pcset",
                    latency_ms=0.0,
                )
            )
    return tr


def test_a_trace_keeps_what_a_script_needs_and_reads_back(tmp_path: Path) -> None:
    path = _trace().write_jsonl(tmp_path / "trace.jsonl")
    recs = [json.loads(line) for line in path.read_text().splitlines()]
    kinds = [r["kind"] for r in recs]
    assert kinds == ["meta"] + ["tick"] * 6 + ["trigger"] * 2  # the documented order
    meta = recs[0]
    assert meta["format"] == "eamp.trace/2"
    assert (meta["ego_length_m"], meta["ego_width_m"]) == (2.2, 1.1)
    assert [r["eval_id"] for r in recs if r["kind"] == "trigger"] == [0, 2]  # by sim time
    obj = recs[1]["objects"][0]
    assert obj[:2] == [7, "car"] and obj[7:] == [0.9, 1.5, -0.25]  # confidence, vx, vy
    ticks = [r for r in recs if r["kind"] == "tick"]
    assert [r["trigger_filtered"] for r in ticks] == [False, False, True, True, True, True]
    assert [r["strategy"] for r in ticks] == [None] * 3 + ["follow"] * 3
    back = load_trace(path)
    assert back.meta["ego_width_m"] == 1.1 and len(back.ticks) == 6


def test_the_ego_path_ends_at_the_final_state_of_the_status(tmp_path: Path) -> None:
    """The last command's result is in the status only; the path (and the plots) end there."""
    tr = _trace()
    assert [t for t, _ in load_trace(tr.write_jsonl(tmp_path / "a.jsonl")).ego_path()] == [
        k * DT for k in range(6)
    ]
    final = EgoState(sim_time_s=6 * DT, tick=6, x_m=0.6, y_m=0.0, yaw_rad=0.0, speed_mps=0.0)
    tr.status = EpisodeStatus(
        sim_time_s=6 * DT, episode_id="e", scenario="s", seed=1, tick=6, state="success", ego=final
    )
    path = load_trace(tr.write_jsonl(tmp_path / "b.jsonl")).ego_path()
    assert len(path) == 7
    assert path[-1][0] == 6 * DT and (path[-1][1]["x_m"], path[-1][1]["speed_mps"]) == (0.6, 0.0)


def test_a_format_1_trace_still_reads_and_plots(tmp_path: Path) -> None:
    """Before object velocities and the ego's size: its rows end at the confidence."""
    path = _trace().write_jsonl(tmp_path / "new.jsonl")
    old = []
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if rec["kind"] == "meta":
            rec = {k: v for k, v in rec.items() if not k.startswith("ego_")}
            rec["format"] = "eamp.trace/1"
        if rec["kind"] == "tick":
            rec["objects"] = [o[:8] for o in rec["objects"]]
        old.append(json.dumps(rec))
    (tmp_path / "old.jsonl").write_text("\n".join(old) + "\n")
    trace = load_trace(tmp_path / "old.jsonl")
    assert trace.meta["format"] == "eamp.trace/1"
    assert plot_bev(trace, tmp_path / "bev.png").stat().st_size > 0


def test_figures_are_drawn_with_and_without_triggers(tmp_path: Path) -> None:
    for name, triggers in (("eamp", True), ("rda", False)):
        path = _trace(triggers).write_jsonl(tmp_path / f"{name}.jsonl")
        trace = load_trace(path)
        for plot in (plot_bev, plot_speed):
            out = plot(trace, tmp_path / f"{name}-{plot.__name__}.png")
            assert out.read_bytes().startswith(b"\x89PNG")
    both = [load_trace(tmp_path / f"{n}.jsonl") for n in ("eamp", "rda")]
    assert plot_fig7(both, tmp_path / "fig7.png").read_bytes().startswith(b"\x89PNG")
