"""``eamp bench trigger``: the gate on held-out episodes of every anomaly kind.

The world runs in-process with the scripted driver (no bus); the trigger engine is the
service's own (same schedule, clip builder, policy and filter). Seeds are the held-out
range (>= 1000, never used for training or validation). Figures:

- ``recall``: anomalies whose first filtered trigger (an evaluation whose filtered bit is 1,
  at effective time >= onset) comes within 2 s of onset; a bit that is still on from an
  overlapping earlier anomaly counts at the first evaluation after onset;
- ``median_delay_s``: median onset-to-trigger delay of those;
- ``recall_rising_edge`` / ``median_delay_rising_edge_s``: the stricter world-metric reading
  (only a False->True edge inside the anomaly window counts; a bit already on, or switched
  on a moment before onset, is a miss);
- ``false_per_min``: rising edges outside every anomaly window (onset .. end + 2 s), per
  minute of driving;
- ``on_fraction_outside_anomalies``: share of evaluations outside every window whose
  filtered bit is on (guards against a gate that is simply always on);
- ``ms_per_clip``: wall time of one gate evaluation (features + model) measured inside the
  gate; ``ms_per_clip_dispatch`` is the ``measured`` latency the events carry (the same
  plus the hop to the worker thread, which grows when the machine is loaded).

Edges are taken at the events' effective time (sim time + measured latency), as the world
metrics do; ``median_delay_paper_latency_s`` repeats the delay with the paper's fixed
333 ms latency added.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from services.trigger.settings import TriggerSettings

RECALL_WINDOW_S = 2.0


def _episode(spec, engine, rate_hz: float, stride: int, max_time_s: float):
    import asyncio

    from services.trigger.clip import decode_frame
    from services.trigger.dataset import period_ticks, scripted_episode

    world, driver, _ = scripted_episode(spec)
    period = period_ticks(rate_hz, world.dt_s)
    need = {(-i * stride) % period for i in range(3)}
    engine.reset(f"{spec.scenario}:{spec.seed}")
    events = []

    async def run() -> None:
        while not world.done and world.time_s < max_time_s:
            k = world.tick
            ego, objs = world.ego_state(), world.perceive()
            engine.add_ego(ego)
            engine.add_objects(objs)
            if k % period in need:
                engine.add_frame(decode_frame(world.camera_frame()))
            events.extend(await engine.step(k, world.time_s))
            world.step(*driver.act(ego, objs))

    asyncio.run(run())
    return world, events


def run_bench(
    settings: TriggerSettings,
    per_scenario: int,
    max_time_s: float,
    progress: bool = True,
    split: str = "test",
) -> dict:
    from services.trigger import splits
    from services.trigger.engine import TriggerEngine
    from services.trigger.latency import PAPER_TRIGGER_MS
    from services.trigger.policies import build_policy
    from services.world import metrics as mx

    policy = build_policy(settings)
    engine = TriggerEngine(
        policy, settings.latency_profile(), settings.rate_hz, settings.clip_stride_ticks
    )
    specs = splits.episodes(split, per_scenario, splits.available(), keyframes_factor=2)
    rows: list[dict] = []
    minutes = 0.0
    false_edges = 0
    evals_outside = 0
    on_outside = 0
    ms: list[float] = []
    evals = 0
    t_start = time.perf_counter()
    bar = None
    if progress:
        from rich.console import Console
        from rich.progress import Progress

        bar = Progress(console=Console(stderr=True))
        bar.start()
        task = bar.add_task("bench trigger", total=len(specs))
    try:
        for spec in specs:
            world, events = _episode(
                spec, engine, settings.rate_hz, settings.clip_stride_ticks, max_time_s
            )
            end = world.time_s
            minutes += end / 60.0
            evals += len(events)
            ms += [e.latency_ms for e in events]
            onsets = [
                mx.Onset(a.key, a.onset_s, a.end_s)
                for a in world.anomalies
                if a.onset_s is not None
            ]
            windows = [
                (o.onset_s, (o.end_s if o.end_s is not None else end) + mx.TRIGGER_GRACE_S)
                for o in onsets
            ]
            for extra_s, tag in ((0.0, ""), (PAPER_TRIGGER_MS / 1000.0, "_paper")):
                eff = [(e.sim_time_s + e.latency_ms / 1000.0 + extra_s, e.filtered) for e in events]
                samples = [mx.TriggerSample(t, f) for t, f in eff]
                edges = mx.rising_edges(samples)
                for o in onsets:
                    key = (spec.scenario, spec.seed, o.key)
                    row = next((r for r in rows if r["id"] == key), None)
                    if row is None:
                        row = {"id": key, "kind": o.key.split(":", 1)[0], "scenario": spec.scenario}
                        rows.append(row)
                    on = [t for t, f in eff if f and o.onset_s <= t <= o.onset_s + RECALL_WINDOW_S]
                    row["delay" + tag] = (on[0] - o.onset_s) if on else None
                    hi = (o.end_s if o.end_s is not None else end) + mx.TRIGGER_GRACE_S
                    hit = [t for t in edges if o.onset_s <= t <= hi]
                    row["edge_delay" + tag] = (hit[0] - o.onset_s) if hit else None
                if not tag:
                    false_edges += sum(
                        1
                        for t in mx.rising_edges(samples)
                        if not any(lo <= t <= hi for lo, hi in windows)
                    )
                    outside = [f for t, f in eff if not any(lo <= t <= hi for lo, hi in windows)]
                    evals_outside += len(outside)
                    on_outside += sum(outside)
            if bar is not None:
                bar.update(task, advance=1, description=f"{spec.scenario}/{spec.seed}")
    finally:
        if bar is not None:
            bar.stop()

    def summary(sel: list[dict]) -> dict:
        def rate(key: str) -> tuple[float | None, float | None]:
            hit = [r[key] for r in sel if r[key] is not None and r[key] <= RECALL_WINDOW_S]
            recall = round(len(hit) / len(sel), 4) if sel else None
            return recall, (round(statistics.median(hit), 3) if hit else None)

        out: dict = {"anomalies": len(sel)}
        out["recall"], out["median_delay_s"] = rate("delay")
        out["recall_paper_latency"], out["median_delay_paper_latency_s"] = rate("delay_paper")
        out["recall_rising_edge"], out["median_delay_rising_edge_s"] = rate("edge_delay")
        return out

    kinds = sorted({r["kind"] for r in rows})
    overall = summary(rows)
    ms_sorted = sorted(ms)
    out = {
        "backend": policy.backend_name or settings.policy,
        "policy": settings.policy,
        **overall,
        "false_per_min": round(false_edges / minutes, 3) if minutes else None,
        "on_fraction_outside_anomalies": (
            round(on_outside / evals_outside, 4) if evals_outside else None
        ),
        "ms_per_clip": round(statistics.fmean(ms), 3) if ms else None,
        "ms_per_clip_p95": round(ms_sorted[int(0.95 * (len(ms) - 1))], 3) if ms else None,
        "episodes": len(specs),
        "evaluations": evals,
        "driving_min": round(minutes, 2),
        "split": split,
        "seeds": (
            f"held-out, >= {splits.TEST_SEED0}"
            if split == "test"
            else f"val, >= {splits.VAL_SEED0}"
        )
        + f", {per_scenario} per scenario (keyframes x2)",
        "settings": {
            "rate_hz": settings.rate_hz,
            "k": settings.k,
            "m": settings.m,
            "stride_ticks": settings.clip_stride_ticks,
            "threshold": settings.threshold,
            "kinds": [k.value for k in settings.kinds],
        },
        "per_kind": {k: summary([r for r in rows if r["kind"] == k]) for k in kinds},
        "per_scenario": {
            s: summary([r for r in rows if r["scenario"] == s]) for s in splits.available()
        },
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    compute = list(getattr(getattr(policy, "gate", None), "compute_ms", []))
    if compute:  # the gate's own compute time, without the worker-thread dispatch
        out["ms_per_clip_dispatch"] = out["ms_per_clip"]
        out["ms_per_clip"] = round(statistics.fmean(compute), 3)
        out["ms_per_clip_p95"] = round(sorted(compute)[int(0.95 * (len(compute) - 1))], 3)
    stats = getattr(getattr(policy, "gate", None), "stats", None)
    if stats:
        out["gate_stats"] = dict(stats)
    return out


def bench_trigger(
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    backend: str = typer.Option("compact", help="gate backend (pcset policy)"),
    policy: str = typer.Option("pcset", help="coordination policy to measure"),
    per_scenario: int = typer.Option(8, min=1, help="held-out seeds per scenario"),
    checkpoint: Path = typer.Option(None, help="compact checkpoint (default: the shipped one)"),
    max_time_s: float = typer.Option(45.0, min=0.05, help="episode length cap (sim s)"),
    split: str = typer.Option("test", help="test (held-out seeds) or val (for tuning)"),
    k: int = typer.Option(None, "--k", help="override EAMP_TRIGGER_K"),
    m: int = typer.Option(None, "--m", help="override EAMP_TRIGGER_M"),
    threshold: float = typer.Option(None, help="override EAMP_TRIGGER_THRESHOLD"),
) -> None:
    """Trigger recall, delay, false triggers and cost on held-out episodes."""
    from services.trigger.settings import TriggerSettings

    over: dict = {"backend": backend, "policy": policy, "latency": "measured"}
    if checkpoint is not None:
        over["checkpoint"] = checkpoint
    for name, v in (("k", k), ("m", m), ("threshold", threshold)):
        if v is not None:
            over[name] = v
    if split not in ("test", "val"):
        raise typer.BadParameter("split must be test or val")
    settings = TriggerSettings(**over)
    res = run_bench(settings, per_scenario, max_time_s, split=split)
    if json_out:
        sys.stdout.write(json.dumps(res) + "\n")
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"trigger bench: {res['policy']}/{res['backend']} ({res['seeds']})")
    cols = (
        "kind",
        "anomalies",
        "recall",
        "delay s",
        "recall @333ms",
        "delay @333ms",
        "recall (edge)",
    )
    for col in cols:
        t.add_column(col)
    for name, r in [*res["per_kind"].items(), ("ALL", res)]:
        t.add_row(
            name,
            str(r["anomalies"]),
            str(r["recall"]),
            str(r["median_delay_s"]),
            str(r["recall_paper_latency"]),
            str(r["median_delay_paper_latency_s"]),
            str(r["recall_rising_edge"]),
        )
    console = Console()
    console.print(t)
    console.print(
        f"false_per_min {res['false_per_min']}  ms_per_clip {res['ms_per_clip']} "
        f"(p95 {res['ms_per_clip_p95']})  episodes {res['episodes']}  "
        f"driving {res['driving_min']} min"
    )
