"""Episode metrics as pure functions (no world state): reuse them anywhere.

Definitions (also in docs/world.md):

- **TTC** (:func:`ttc_constant_velocity`): both the ego and each agent keep their current
  velocity vector; their oriented boxes are swept forward in steps of ``step_s`` (0.05 s) up to
  ``horizon_s`` (5 s). The TTC is the first sampled time at which the boxes overlap (0 if they
  overlap now); None if they never do within the horizon. Only agents whose centre is ahead of
  the ego's centre (in the ego frame) *or* whose boxes already overlap count ("front and crossing
  agents"): the ego cannot act on traffic closing in from behind.
- **min TTC**: the smallest per-tick TTC of the episode; None if no tick had a finite TTC.
- **SVar**: the population standard deviation (ddof=0) of the ego speed over all ticks.
- **TLen**: the length of the path driven by the ego (sum of step displacements).
- **FTime**: the sim time at which the episode ended (goal reached, collision or timeout).
- **trigger delay** of an anomaly: effective time (``sim_time_s + latency_ms/1000``) of the first
  rising edge of the *filtered* trigger at or after the onset and before ``end + grace_s`` minus
  the onset; None if there is none (missed).
- **false triggers per minute**: rising edges of the filtered trigger outside every anomaly
  window ``[onset, end + grace_s]`` (end: episode end if the anomaly never ended), divided by
  the episode duration in minutes.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from services.world.geometry import box_corners, box_distance, boxes_overlap

TTC_HORIZON_S = 5.0
TTC_STEP_S = 0.05
TRIGGER_GRACE_S = 2.0


@dataclass(frozen=True)
class Box:
    """A box with a constant velocity (world frame)."""

    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    vx_mps: float = 0.0
    vy_mps: float = 0.0


def ttc_constant_velocity(
    ego: Box,
    agents: Sequence[Box] | np.ndarray,
    horizon_s: float = TTC_HORIZON_S,
    step_s: float = TTC_STEP_S,
    front_only: bool = True,
) -> float | None:
    """Worst (smallest) constant-velocity TTC between ``ego`` and any agent; None: no conflict.

    ``agents`` is a sequence of :class:`Box` or an (N, 7) array with the same field order.
    """
    a = (
        np.asarray(agents, dtype=float).reshape(-1, 7)
        if isinstance(agents, np.ndarray)
        else np.array(
            [[b.x_m, b.y_m, b.yaw_rad, b.length_m, b.width_m, b.vx_mps, b.vy_mps] for b in agents],
            dtype=float,
        ).reshape(-1, 7)
    )
    if len(a) == 0:
        return None
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    if front_only:
        # the agent centre must be ahead of the ego centre, or the boxes overlap already
        ahead = ((a[:, 0] - ego.x_m) * c + (a[:, 1] - ego.y_m) * s) > 0.0
        now = boxes_overlap(
            box_corners(ego.x_m, ego.y_m, ego.yaw_rad, ego.length_m, ego.width_m),
            box_corners(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]),
        )
        a = a[ahead | now]
        if len(a) == 0:
            return None
    # reach filter: boxes that cannot meet within the horizon are skipped
    rx, ry = a[:, 0] - ego.x_m, a[:, 1] - ego.y_m
    rvx, rvy = a[:, 5] - ego.vx_mps, a[:, 6] - ego.vy_mps
    reach = (
        np.hypot(rvx, rvy) * horizon_s
        + (np.hypot(a[:, 3], a[:, 4]) + math.hypot(ego.length_m, ego.width_m)) / 2
    )
    a = a[np.hypot(rx, ry) <= reach]
    if len(a) == 0:
        return None
    t = np.arange(0.0, horizon_s + 1e-9, step_s)  # (T,)
    ego_c = box_corners(
        ego.x_m + ego.vx_mps * t,
        ego.y_m + ego.vy_mps * t,
        np.full_like(t, ego.yaw_rad),
        np.full_like(t, ego.length_m),
        np.full_like(t, ego.width_m),
    )  # (T, 4, 2)
    ax = a[:, None, 0] + a[:, None, 5] * t[None, :]
    ay = a[:, None, 1] + a[:, None, 6] * t[None, :]
    ag_c = box_corners(
        ax,
        ay,
        np.broadcast_to(a[:, None, 2], ax.shape),
        np.broadcast_to(a[:, None, 3], ax.shape),
        np.broadcast_to(a[:, None, 4], ax.shape),
    )  # (N, T, 4, 2)
    hit = boxes_overlap(ego_c[None], ag_c)  # (N, T)
    any_hit = hit.any(axis=1)
    if not any_hit.any():
        return None
    first = np.argmax(hit, axis=1)
    return float(t[first[any_hit]].min())


def min_ttc(per_tick: Iterable[float | None]) -> float | None:
    """The smallest finite TTC of an episode; None when no tick had one."""
    vals = [v for v in per_tick if v is not None]
    return min(vals) if vals else None


def min_distance(ego: Box, agents: Sequence[Box]) -> float | None:
    """Smallest box-to-box clearance (0 when touching); None without agents."""
    if not agents:
        return None
    e = box_corners(ego.x_m, ego.y_m, ego.yaw_rad, ego.length_m, ego.width_m)
    a = np.array([[b.x_m, b.y_m, b.yaw_rad, b.length_m, b.width_m] for b in agents])
    c = box_corners(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])
    return float(box_distance(e[None], c).min())


def speed_std(speeds_mps: Sequence[float]) -> float:
    """SVar: population standard deviation of the ego speed (m/s)."""
    if len(speeds_mps) == 0:
        return 0.0
    return float(np.std(np.asarray(speeds_mps, dtype=float)))


def path_length(xs_m: Sequence[float], ys_m: Sequence[float]) -> float:
    """TLen: length of the polyline through the ego positions (m)."""
    if len(xs_m) < 2:
        return 0.0
    return float(np.hypot(np.diff(xs_m), np.diff(ys_m)).sum())


@dataclass(frozen=True)
class TriggerSample:
    """One trigger evaluation as the metrics need it."""

    effective_s: float
    filtered: bool


@dataclass(frozen=True)
class Onset:
    key: str
    onset_s: float | None
    end_s: float | None


def rising_edges(samples: Sequence[TriggerSample]) -> list[float]:
    """Effective times at which the filtered bit goes False -> True (it starts False)."""
    out: list[float] = []
    prev = False
    for smp in sorted(samples, key=lambda x: x.effective_s):
        if smp.filtered and not prev:
            out.append(smp.effective_s)
        prev = smp.filtered
    return out


def trigger_delays(
    onsets: Sequence[Onset],
    samples: Sequence[TriggerSample],
    episode_end_s: float,
    grace_s: float = TRIGGER_GRACE_S,
) -> dict[str, float | None]:
    """Per anomaly: delay from onset to the first filtered rising edge in its window."""
    edges = rising_edges(samples)
    out: dict[str, float | None] = {}
    for o in onsets:
        if o.onset_s is None:
            continue
        end = (o.end_s if o.end_s is not None else episode_end_s) + grace_s
        hits = [t for t in edges if o.onset_s <= t <= end]
        out[o.key] = (hits[0] - o.onset_s) if hits else None
    return out


def false_triggers_per_min(
    onsets: Sequence[Onset],
    samples: Sequence[TriggerSample],
    episode_end_s: float,
    grace_s: float = TRIGGER_GRACE_S,
) -> float:
    """Rising edges outside every anomaly window, per minute of episode."""
    if episode_end_s <= 0:
        return 0.0
    windows = [
        (o.onset_s, (o.end_s if o.end_s is not None else episode_end_s) + grace_s)
        for o in onsets
        if o.onset_s is not None
    ]
    false = [t for t in rising_edges(samples) if not any(lo <= t <= hi for lo, hi in windows)]
    return len(false) / (episode_end_s / 60.0)


def strategy_counts(strategies: Iterable[str]) -> dict[str, int]:
    """How often each strategy was decided."""
    return dict(sorted(Counter(str(s) for s in strategies).items()))
