"""Episode traces: what the recorder heard on the bus, as one JSONL file per episode.

A trace has one record per line, each with a ``kind``:

- ``meta``: scenario, seed, method, latency profile, mode, episode id, trace format, the
  robot's length, width and wheelbase;
- ``route``: the global route (points ``[x_m, y_m, left_bound_m, right_bound_m,
  speed_limit_mps]``) and lane width;
- ``tick`` (one per world tick): sim time, ego state, the controller's command, the active
  strategy, the trigger bits in force (raw and filtered, zero-order held from the newest event
  whose effective time has passed) and the perceived objects
  ``[id, cls, x_m, y_m, yaw_rad, length_m, width_m, confidence, vx_mps, vy_mps]``;
- ``trigger`` / ``decision``: every trigger event and strategy decision, with its
  ``effective_s`` (sim time + latency);
- ``status``: the world's final EpisodeStatus with the metrics and the robot's final state
  (``ego``: the one the last command led to, which no tick record holds).

Pure: no bus here (the recorder in :mod:`eamp.experiments.episode` fills a :class:`Trace`).
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.files import write_atomic
from shared.messages import (
    ControlCommand,
    EgoState,
    EpisodeStatus,
    ObjectList,
    Route,
    StrategyDecision,
    TriggerEvent,
    WorldTick,
)

TRACE_FORMAT = "eamp.trace/2"
#: formats load_trace reads: /1 had no object velocities (its object rows end at confidence)
READABLE_FORMATS = ("eamp.trace/1", TRACE_FORMAT)


class TraceError(ValueError):
    pass


@dataclass
class Trace:
    """Everything recorded for one episode, keyed by tick where it has one."""

    meta: dict[str, Any] = field(default_factory=dict)
    route: Route | None = None
    ticks: dict[int, WorldTick] = field(default_factory=dict)
    egos: dict[int, EgoState] = field(default_factory=dict)
    commands: dict[int, ControlCommand] = field(default_factory=dict)
    objects: dict[int, ObjectList] = field(default_factory=dict)
    triggers: list[TriggerEvent] = field(default_factory=list)
    decisions: list[StrategyDecision] = field(default_factory=list)
    status: EpisodeStatus | None = None

    # --- derived ---------------------------------------------------------------------------
    def tick_numbers(self) -> list[int]:
        return sorted(set(self.egos) | set(self.commands))

    def trigger_bits(self) -> list[tuple[float, bool, bool]]:
        """(effective_s, raw, filtered) of every trigger event, in effect order."""
        evs = sorted(self.triggers, key=lambda e: (e.sim_time_s + e.latency_ms / 1000, e.eval_id))
        return [(e.sim_time_s + e.latency_ms / 1000.0, e.raw, e.filtered) for e in evs]

    def tick_records(self) -> list[dict[str, Any]]:
        bits = self.trigger_bits()
        times = [b[0] for b in bits]
        out = []
        for k in self.tick_numbers():
            ego = self.egos.get(k)
            cmd = self.commands.get(k)
            t = ego.sim_time_s if ego is not None else (cmd.sim_time_s if cmd else 0.0)
            i = bisect.bisect_right(times, t + 1e-9) - 1
            raw, filt = (bits[i][1], bits[i][2]) if i >= 0 else (False, False)
            objs = self.objects.get(k)
            out.append(
                {
                    "kind": "tick",
                    "tick": k,
                    "t_s": t,
                    "ego": None
                    if ego is None
                    else {
                        "x_m": ego.x_m,
                        "y_m": ego.y_m,
                        "yaw_rad": ego.yaw_rad,
                        "speed_mps": ego.speed_mps,
                        "steer_rad": ego.steer_rad,
                        "accel_mps2": ego.accel_mps2,
                    },
                    "cmd": None
                    if cmd is None
                    else {
                        "speed_mps": cmd.speed_mps,
                        "steer_rad": cmd.steer_rad,
                        "solve_ms": round(cmd.solve_ms, 3),
                        "solver_status": cmd.solver_status,
                        "fallback": cmd.fallback,
                        "lockstep_gaps": cmd.lockstep_gaps,
                    },
                    "strategy": None
                    if cmd is None or cmd.active_strategy is None
                    else cmd.active_strategy.value,
                    "trigger_raw": raw,
                    "trigger_filtered": filt,
                    "objects": []
                    if objs is None
                    else [
                        [
                            o.id,
                            o.cls.value,
                            round(o.x_m, 3),
                            round(o.y_m, 3),
                            round(o.yaw_rad, 4),
                            o.length_m,
                            o.width_m,
                            o.confidence,
                            round(o.vx_mps, 4),
                            round(o.vy_mps, 4),
                        ]
                        for o in objs.objects
                    ],
                }
            )
        return out

    def records(self) -> list[dict[str, Any]]:
        meta = {"kind": "meta", "format": TRACE_FORMAT, **self.meta}
        if self.egos:  # the robot's box and wheelbase (a scenario may set its own)
            first = self.egos[min(self.egos)]
            meta.update(
                ego_length_m=first.length_m,
                ego_width_m=first.width_m,
                ego_wheelbase_m=first.wheelbase_m,
            )
        recs: list[dict[str, Any]] = [meta]
        if self.route is not None:
            r = self.route
            recs.append(
                {
                    "kind": "route",
                    "route_id": r.route_id,
                    "lane_width_m": r.lane_width_m,
                    "points": [
                        [p.x_m, p.y_m, p.left_bound_m, p.right_bound_m, p.speed_limit_mps]
                        for p in r.points
                    ],
                }
            )
        recs.extend(self.tick_records())
        for e in sorted(self.triggers, key=lambda e: (e.sim_time_s, e.eval_id)):  # (a restart)
            d = e.model_dump(mode="json")
            d.update(kind="trigger", effective_s=e.sim_time_s + e.latency_ms / 1000.0)
            recs.append(d)
        for dec in sorted(self.decisions, key=lambda d: (d.sim_time_s, d.trigger_eval_id or 0)):
            d = dec.model_dump(mode="json")
            d.update(kind="decision", effective_s=dec.sim_time_s + dec.latency_ms / 1000.0)
            recs.append(d)
        if self.status is not None:
            recs.append({"kind": "status", **self.status.model_dump(mode="json")})
        return recs

    def write_jsonl(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        lines = (json.dumps(rec, separators=(",", ":")) + "\n" for rec in self.records())
        return write_atomic(path, "".join(lines))


@dataclass
class TraceFile:
    """A trace read back from JSONL (plain records; what the plots use)."""

    meta: dict[str, Any]
    route: dict[str, Any] | None
    ticks: list[dict[str, Any]]
    triggers: list[dict[str, Any]]
    decisions: list[dict[str, Any]]
    status: dict[str, Any] | None

    def ego_path(self) -> list[tuple[float, dict[str, Any]]]:
        """(sim time, ego) at every traced tick, then the final state the status carries.

        The final state is the one the last command led to; without it a path ends one
        step short of where the robot stopped.
        """
        out = [(t["t_s"], t["ego"]) for t in self.ticks if t["ego"]]
        final = (self.status or {}).get("ego")
        if final and (not out or final["sim_time_s"] > out[-1][0]):
            out.append((final["sim_time_s"], final))
        return out


def load_trace(path: Path) -> TraceFile:
    """Read a trace written by :meth:`Trace.write_jsonl`; a bad line names its number."""
    meta: dict[str, Any] = {}
    route = status = None
    ticks, triggers, decisions = [], [], []
    with Path(path).open() as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                kind = rec.pop("kind")
            except (json.JSONDecodeError, KeyError, AttributeError) as exc:
                raise TraceError(f"{path}:{n}: not a trace record ({exc})") from None
            if kind == "meta":
                meta = rec
            elif kind == "route":
                route = rec
            elif kind == "tick":
                ticks.append(rec)
            elif kind == "trigger":
                triggers.append(rec)
            elif kind == "decision":
                decisions.append(rec)
            elif kind == "status":
                status = rec
            else:
                raise TraceError(f"{path}:{n}: unknown record kind {kind!r}")
    if meta.get("format") not in READABLE_FORMATS:
        raise TraceError(f"{path}: not an {TRACE_FORMAT} file (meta: {meta.get('format')!r})")
    return TraceFile(meta, route, ticks, triggers, decisions, status)
