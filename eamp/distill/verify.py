"""Physical verification (Algorithm 2, lines 5-6): restore the keyframe's world snapshot and
roll out the closed loop with the project's own SMPC holding strategy s for a horizon.

A rollout is **feasible** when, within the horizon,

- the ego collides with nothing (oriented-box overlap, as the world records it),
- the ego does not leave the drivable road (a road departure), and
- it keeps a safety margin: min TTC (front and crossing agents, constant velocity, as the
  world's metric) >= ``min_ttc_s`` and min box clearance >= ``min_clearance_m`` (the SMPC's
  soft obstacle constraints avoid most contacts, so a strategy that only scrapes past is not
  counted as verified), and
- it does not stagnate: in the last ``stagnation_window_s`` of the horizon the ego advances
  at least ``stagnation_min_m`` along the road, unless it reached its goal.

By default the rollout holds ``s`` for the whole horizon, as every dataset so far was built.
The deployed switching does not: it returns to the nominal template ``hold_s`` (3 s) after
the trigger goes off. With ``release_after_event_s`` the rollout does the same from the
ground truth: ``s`` stays in force while a scripted anomaly that has begun is still active
and for that long after the last one ended (at least that long after the keyframe), then
the nominal template drives the rest (see :func:`released`). A ``stop`` that waits out a
crossing is then not counted as stagnation. It releases earlier than the loop would: the
ground truth leads the trigger, and s applies at the keyframe, not after the latency.

Each rollout is also **scored** (higher is better), to rank feasible strategies:
``score = progress_m - ttc_weight * max(0, ttc_ref_s - min_ttc_s)
- clearance_weight * max(0, clearance_ref_m - min_clearance_m)``: progress along the road,
penalised for coming close (min TTC over front/crossing agents, constant velocity; min box
clearance). Regret of a strategy = best feasible score - its score (infeasible: None).

The controller runs every ``control_every`` world ticks (zero-order hold between solves);
its solver is built once per worker and reset (plan forgotten) before each rollout. The
default (1) solves at the deployed 20 Hz: at 6.7 Hz (3) some overtakes the deployed
controller completes are rejected, and their samples are labelled ``cruise``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from shared.messages import STRATEGIES, Strategy


class VerifyConfig(BaseModel):
    """How a strategy is verified (stored in the dataset card)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    horizon_s: float = Field(default=8.0, gt=0.0, description="closed-loop rollout length")
    control_every: int = Field(
        default=1, ge=1, le=10, description="world ticks per SMPC solve (1 = as deployed, 20 Hz)"
    )
    min_ttc_s: float = Field(default=1.5, ge=0.0, description="safety margin: min TTC")
    min_clearance_m: float = Field(default=0.3, ge=0.0, description="safety margin: clearance")
    stagnation_window_s: float = Field(default=3.0, gt=0.0)
    stagnation_min_m: float = Field(default=0.5, ge=0.0)
    ttc_ref_s: float = Field(default=2.0, ge=0.0)
    ttc_weight: float = Field(default=3.0, ge=0.0)
    clearance_ref_m: float = Field(default=0.5, ge=0.0)
    clearance_weight: float = Field(default=6.0, ge=0.0)
    release_after_event_s: float | None = Field(
        default=None,
        gt=0.0,
        description="None: hold the strategy for the whole horizon (every dataset so far); "
        "a number: nominal template this long after the anomalies end (the deployed hold: 3)",
    )


def released(
    anomalies: Sequence[Any], start_s: float, now_s: float, release_s: float | None
) -> bool:
    """Pure: has the strategy decided at ``start_s`` given way to the nominal template by
    ``now_s``? Never with ``release_s`` None; otherwise once no anomaly that has begun is
    active and ``release_s`` has passed since the last one ended (and since ``start_s``: a
    decision runs for at least the hold, as in the deployed switching). ``anomalies``: the
    world's ``AnomalyRecord``s (``onset_s``/``end_s`` None until they happen)."""
    if release_s is None:
        return False
    quiet_from = start_s
    for a in anomalies:
        if a.onset_s is None or a.onset_s > now_s:
            continue
        if a.end_s is None or a.end_s > now_s:
            return False
        quiet_from = max(quiet_from, a.end_s)
    return now_s - quiet_from >= release_s - 1e-9


@dataclass(frozen=True)
class RolloutResult:
    strategy: str
    feasible: bool
    reason: str  # "ok", "collision", "road_departure", "low_ttc", "low_clearance", "stagnation"
    progress_m: float
    min_ttc_s: float | None
    min_clearance_m: float | None
    score: float
    final_speed_mps: float
    solver_failures: int
    detail: str = ""
    released_s: float | None = None  # s after the keyframe the nominal template took over

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        if out["released_s"] is None:  # held throughout: the records of every build so far
            del out["released_s"]
        return out


def rollout(
    world: Any, snapshot: Any, mpc: Any, strategy: Strategy | str, config: VerifyConfig
) -> RolloutResult:
    """Restore ``snapshot`` into ``world`` and drive ``horizon_s`` under ``strategy``."""
    from services.world import metrics as mx

    strategy = Strategy(strategy)
    world.restore(snapshot)
    mpc.reset()
    route = world.route()
    n_ticks = round(config.horizon_s / world.dt_s)
    n_col = len(world.collisions)
    n_dep = len(world.road_departures)
    s_start = world.ego_s_m
    s_hist = [s_start]
    min_ttc: float | None = None
    min_clear: float | None = None
    failures = 0
    cmd = None
    start_s = world.time_s
    in_force: Strategy | None = strategy
    released_s: float | None = None
    for k in range(n_ticks):
        if k % config.control_every == 0:
            now_s = world.time_s
            if in_force is not None and released(
                world.anomalies, start_s, now_s, config.release_after_event_s
            ):
                in_force, released_s = None, round(now_s - start_s, 4)
            cmd = mpc.make_step(world.ego_state(), world.perceive(), route, in_force)
            if cmd.fallback is not None:
                failures += 1
            if world.n:
                ego = world.ego_box()
                arr = world.agent_array()
                clearance, ttc = mx.pair_geometry(ego, arr)
                t_best = float(mx.front_ttc(ego, arr, clearance, ttc).min())
                if math.isfinite(t_best):
                    min_ttc = t_best if min_ttc is None else min(min_ttc, t_best)
                c_best = max(float(clearance.min()), 0.0)
                min_clear = c_best if min_clear is None else min(min_clear, c_best)
        assert cmd is not None
        world.step(cmd.speed_mps, cmd.steer_rad)
        s_hist.append(world.ego_s_m)
        if world.done:
            break
    progress = world.ego_s_m - s_start
    reason, detail = "ok", ""
    if len(world.collisions) > n_col or world.outcome.state == "collision":
        reason, detail = "collision", world.outcome.reason
        min_clear = 0.0
    elif len(world.road_departures) > n_dep:
        dep = world.road_departures[-1]
        reason, detail = "road_departure", f"left the road ({dep.side}) at t={dep.time_s:.2f}s"
    elif min_ttc is not None and min_ttc < config.min_ttc_s:
        reason, detail = "low_ttc", f"min TTC {min_ttc:.2f} s < {config.min_ttc_s:.2f} s"
    elif min_clear is not None and min_clear < config.min_clearance_m:
        reason = "low_clearance"
        detail = f"min clearance {min_clear:.2f} m < {config.min_clearance_m:.2f} m"
    elif world.outcome.state != "success":
        w = round(config.stagnation_window_s / world.dt_s)
        recent = s_hist[-1] - s_hist[max(0, len(s_hist) - 1 - w)]
        if len(s_hist) - 1 >= w and recent < config.stagnation_min_m:
            reason = "stagnation"
            detail = f"advanced {recent:.2f} m in the last {config.stagnation_window_s:.1f} s"
    score = progress
    if min_ttc is not None:
        score -= config.ttc_weight * max(0.0, config.ttc_ref_s - min_ttc)
    if min_clear is not None:
        score -= config.clearance_weight * max(0.0, config.clearance_ref_m - min_clear)
    return RolloutResult(
        strategy=strategy.value,
        feasible=reason == "ok",
        reason=reason,
        progress_m=round(progress, 4),
        min_ttc_s=None if min_ttc is None else round(min_ttc, 4),
        min_clearance_m=None if min_clear is None else round(min_clear, 4),
        score=round(score, 4),
        final_speed_mps=round(world.ego_state().speed_mps, 4),
        solver_failures=failures,
        detail=detail,
        released_s=released_s,
    )


def best_feasible(results: dict[str, RolloutResult]) -> str | None:
    """Highest-scoring feasible strategy (ties: the order of S); None if none is feasible."""
    feas = [r for r in results.values() if r.feasible]
    if not feas:
        return None
    order = {s.value: i for i, s in enumerate(STRATEGIES)}
    return max(feas, key=lambda r: (r.score, -order[r.strategy])).strategy


def regrets(results: dict[str, RolloutResult]) -> dict[str, float | None]:
    best = best_feasible(results)
    if best is None:
        return {k: None for k in results}
    top = results[best].score
    return {k: (round(top - r.score, 4) if r.feasible else None) for k, r in results.items()}


def verified_label(teacher: str, results: dict[str, RolloutResult]) -> tuple[str | None, str]:
    """The label SAcc is measured against, and where it came from.

    The teacher's s* when its rollout is feasible ("teacher"); otherwise the best feasible
    strategy of the outcome table ("best_feasible"); None when nothing is feasible.
    """
    r = results.get(teacher)
    if r is not None and r.feasible:
        return teacher, "teacher"
    best = best_feasible(results)
    return best, "best_feasible" if best is not None else "none"


def near_best_label(
    teacher: str, results: dict[str, RolloutResult], margin_m: float
) -> tuple[str | None, str]:
    """A stricter training label: the teacher's s* only if it is feasible *and* within
    ``margin_m`` of the best feasible score, else the best feasible strategy.

    Algorithm 2 keeps any feasible s*; over an 8 s horizon that includes crawling behind a
    slow platoon when overtaking was feasible and 15 m ahead. Needs the full outcome table.
    """
    missing = [s.value for s in STRATEGIES if s.value not in results]
    if missing:
        raise ValueError(f"near-best label needs every strategy rolled out; missing {missing}")
    best = best_feasible(results)
    if best is None:
        return None, "none"
    r = results[teacher]
    if r.feasible and results[best].score - r.score <= margin_m:
        return teacher, "teacher"
    return best, "best_feasible"
