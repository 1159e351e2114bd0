"""Episode metrics as pure functions (no world state): reuse them anywhere.

Definitions (also in docs/world.md):

- **TTC** (:func:`ttc_constant_velocity`): both the ego and each agent keep their current
  velocity vector and heading; their oriented boxes translate up to ``horizon_s`` (5 s). The
  TTC is the first time the boxes overlap (0 if they overlap now), computed exactly with the
  separating-axis theorem in continuous time; None if they never do within the horizon.
  Only agents whose centre is ahead of the ego's centre in its direction of travel (in the
  ego frame; behind it while the ego reverses) *or* whose boxes already overlap count
  ("front and crossing agents"): the ego cannot act on traffic closing in from behind.
- **min TTC**: the smallest per-tick TTC of the episode; None if no tick had a finite TTC.
- **SVar**: the population standard deviation (ddof=0) of the ego speed (its magnitude)
  over all ticks.
- **TLen**: the length of the path driven by the ego (sum of step displacements).
- **FTime**: the sim time at which the episode ended (goal reached, collision or timeout).
- **trigger delay** of an anomaly: effective time (``sim_time_s + latency_ms/1000``) of the first
  trigger evaluation with ``filtered=True`` at or after the onset and before ``end + grace_s``
  minus the onset; None if there is none (missed). (A bit still high from an earlier event
  counts at its next evaluation after the onset.)
- **false triggers per minute**: rising edges of the filtered trigger outside every anomaly
  window ``[onset, end + grace_s]`` (end: episode end if the anomaly never ended), divided by
  the episode duration in minutes.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from services.world.dynamics import slip_angle
from services.world.geometry import box_corners, box_distance
from shared.messages import (
    ControlCommand,
    EgoState,
    EpisodeMetrics,
    StrategyDecision,
    TriggerEvent,
)

#: Which definitions a result was measured with; stored with every bench result, whose
#: resume runs an older one again. 2 (2026-12-24): SVar of the speed's magnitude, the
#: ego's TTC velocity along its course, no onset for an agent off the map.
METRICS_VERSION = 2
TTC_HORIZON_S = 5.0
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


def _as_array(agents: Sequence[Box] | np.ndarray) -> np.ndarray:
    if isinstance(agents, np.ndarray):
        return np.asarray(agents, dtype=float).reshape(-1, 7)
    return np.array(
        [[b.x_m, b.y_m, b.yaw_rad, b.length_m, b.width_m, b.vx_mps, b.vy_mps] for b in agents],
        dtype=float,
    ).reshape(-1, 7)


def pair_geometry(
    ego: Box, agents: Sequence[Box] | np.ndarray, horizon_s: float = TTC_HORIZON_S
) -> tuple[np.ndarray, np.ndarray]:
    """Per agent: (clearance_m, ttc_s) against the ego, exactly, by the separating-axis theorem.

    ``clearance_m`` is the largest gap between the boxes' projections over the four box axes
    (<= 0: overlapping). It equals the Euclidean clearance when the closest features are
    parallel faces and is a lower bound otherwise (corner to corner).

    ``ttc_s`` is the first time in [0, horizon_s] at which the boxes overlap when both keep
    their current velocity vector and heading (constant-velocity translation); inf if never.
    Projections move linearly in time, so each axis gives an interval of overlapping times and
    the TTC is the start of their intersection: exact, no time sampling.
    """
    a = _as_array(agents)
    n = len(a)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    ce, se = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    ca, sa = np.cos(a[:, 2]), np.sin(a[:, 2])
    # axes (N, 4, 2): ego forward, ego left, agent forward, agent left
    axes = np.empty((n, 4, 2))
    axes[:, 0] = (ce, se)
    axes[:, 1] = (-se, ce)
    axes[:, 2, 0], axes[:, 2, 1] = ca, sa
    axes[:, 3, 0], axes[:, 3, 1] = -sa, ca
    # projection of a box = centre projection +- half extents along the axis
    ecx = axes[..., 0] * ego.x_m + axes[..., 1] * ego.y_m
    acx = axes[..., 0] * a[:, None, 0] + axes[..., 1] * a[:, None, 1]
    hl_e, hw_e = ego.length_m / 2, ego.width_m / 2
    er = (
        np.abs(axes[..., 0] * ce + axes[..., 1] * se) * hl_e
        + np.abs(-axes[..., 0] * se + axes[..., 1] * ce) * hw_e
    )
    ar = np.abs(axes[..., 0] * ca[:, None] + axes[..., 1] * sa[:, None]) * (a[:, None, 3] / 2) + (
        np.abs(-axes[..., 0] * sa[:, None] + axes[..., 1] * ca[:, None]) * (a[:, None, 4] / 2)
    )
    e0, e1 = ecx - er, ecx + er
    a0, a1 = acx - ar, acx + ar
    gaps = np.maximum(e0 - a1, a0 - e1)  # (N, 4)
    clearance = gaps.max(axis=1)
    rate = axes[..., 0] * (a[:, None, 5] - ego.vx_mps) + axes[..., 1] * (a[:, None, 6] - ego.vy_mps)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_a = (e0 - a1) / rate  # agent's max edge reaches the ego's min edge
        t_b = (e1 - a0) / rate  # agent's min edge passes the ego's max edge
    pos = rate > 1e-12
    neg = rate < -1e-12
    still = ~(pos | neg)
    lo = np.where(pos, t_a, np.where(neg, t_b, -np.inf))
    hi = np.where(pos, t_b, np.where(neg, t_a, np.inf))
    # a non-moving axis either always overlaps or never does
    never = still & (gaps > 0)
    lo = np.where(never, np.inf, lo)
    t_in = np.maximum(lo.max(axis=1), 0.0)
    t_out = hi.min(axis=1)
    ttc = np.where((t_in <= t_out) & (t_in <= horizon_s), t_in, np.inf)
    return clearance, ttc


def pair_geometry_row(
    ego: Box,
    x_m: float,
    y_m: float,
    cos_yaw: float,
    sin_yaw: float,
    length_m: float,
    width_m: float,
    vx_mps: float,
    vy_mps: float,
    horizon_s: float = TTC_HORIZON_S,
) -> tuple[float, float]:
    """:func:`pair_geometry` for one agent in plain float arithmetic, bit for bit.

    Each step is the same IEEE operation, in the same order, as the vectorised version
    (``numpy.maximum``/``minimum`` keep the second operand on ties, and so do these), so the
    world can compute the few agents that matter without the fixed cost of ~50 array calls.
    ``cos_yaw``/``sin_yaw`` are the agent's ``np.cos``/``np.sin`` of its yaw, as there.
    """
    ce, se = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    ex, ey = ego.x_m, ego.y_m
    hl_e, hw_e = ego.length_m / 2, ego.width_m / 2
    hl_a, hw_a = length_m / 2, width_m / 2
    rvx, rvy = vx_mps - ego.vx_mps, vy_mps - ego.vy_mps
    ca, sa = cos_yaw, sin_yaw
    clearance = lo_max = hi_min = 0.0
    for k, (ux, uy) in enumerate(((ce, se), (-se, ce), (ca, sa), (-sa, ca))):
        ecx = ux * ex + uy * ey
        acx = ux * x_m + uy * y_m
        er = abs(ux * ce + uy * se) * hl_e + abs(-ux * se + uy * ce) * hw_e
        ar = abs(ux * ca + uy * sa) * hl_a + abs(-ux * sa + uy * ca) * hw_a
        e0, e1 = ecx - er, ecx + er
        a0, a1 = acx - ar, acx + ar
        g1, g2 = e0 - a1, a0 - e1
        gap = g1 if g1 > g2 else g2
        rate = ux * rvx + uy * rvy
        if rate > 1e-12:
            lo, hi = (e0 - a1) / rate, (e1 - a0) / rate
        elif rate < -1e-12:
            lo, hi = (e1 - a0) / rate, (e0 - a1) / rate
        else:
            lo, hi = (math.inf if gap > 0 else -math.inf), math.inf
        if k == 0:
            clearance, lo_max, hi_min = gap, lo, hi
        else:
            clearance = clearance if clearance > gap else gap
            lo_max = lo_max if lo_max > lo else lo
            hi_min = hi_min if hi_min < hi else hi
    t_in = lo_max if lo_max > 0.0 else 0.0
    ttc = t_in if (t_in <= hi_min and t_in <= horizon_s) else math.inf
    return clearance, ttc


def reversing(ego: Box) -> bool:
    """Whether the ego's velocity points against its heading (it backs up)."""
    return ego.vx_mps * math.cos(ego.yaw_rad) + ego.vy_mps * math.sin(ego.yaw_rad) < 0.0


def ttc_constant_velocity(
    ego: Box,
    agents: Sequence[Box] | np.ndarray,
    horizon_s: float = TTC_HORIZON_S,
    front_only: bool = True,
) -> float | None:
    """Worst (smallest) constant-velocity TTC between ``ego`` and any agent; None: no conflict.

    ``agents`` is a sequence of :class:`Box` or an (N, 7) array with the same field order.
    With ``front_only`` only agents whose centre is ahead of the ego centre (or that overlap
    already) count: front and crossing agents, not traffic closing in from behind. "Ahead"
    is the direction of travel: behind the ego while it reverses (its velocity points
    against its heading), since that is what a reversing robot can run into.
    """
    a = _as_array(agents)
    if len(a) == 0:
        return None
    clearance, ttc = pair_geometry(ego, a, horizon_s)
    if front_only:
        ttc = front_ttc(ego, a, clearance, ttc)
    best = float(ttc.min())
    return best if math.isfinite(best) else None


def front_ttc(ego: Box, a: np.ndarray, clearance: np.ndarray, ttc: np.ndarray) -> np.ndarray:
    """``ttc`` (from :func:`pair_geometry` of ``a``, an (N, 7) array) with inf for every
    agent that is neither ahead in the direction of travel nor overlapping."""
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    lon = (a[:, 0] - ego.x_m) * c + (a[:, 1] - ego.y_m) * s
    ahead = lon < 0.0 if reversing(ego) else lon > 0.0
    return np.where(ahead | (clearance <= 0), ttc, np.inf)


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
    """SVar: population standard deviation of the ego speed (m/s), the magnitude: backing
    up at 1 m/s is as smooth as driving on at 1 m/s (a signed velocity's spread would count
    the direction change as a speed change of twice the speed)."""
    if len(speeds_mps) == 0:
        return 0.0
    return float(np.std(np.abs(np.asarray(speeds_mps, dtype=float))))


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
    """Per anomaly: delay from onset to the first filtered trigger in its window."""
    fired = sorted(smp.effective_s for smp in samples if smp.filtered)
    out: dict[str, float | None] = {}
    for o in onsets:
        if o.onset_s is None:
            continue
        end = (o.end_s if o.end_s is not None else episode_end_s) + grace_s
        hits = [t for t in fired if o.onset_s <= t <= end]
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


def gap_kind(gap: str) -> str:
    """A gap's name with its counts as ``#`` (``trigger:41/42`` -> ``trigger:#/#``), so an
    episode has a few kinds, not one per count."""
    return re.sub(r"\d+", "#", gap)


def ego_box(ego: EgoState) -> Box:
    """The robot's footprint with its centre's velocity, along yaw + slip angle as the
    centre-of-gravity bicycle moves it (what :func:`ttc_constant_velocity` takes)."""
    course = ego.yaw_rad + slip_angle(ego.steer_rad)
    vx, vy = ego.speed_mps * math.cos(course), ego.speed_mps * math.sin(course)
    return Box(ego.x_m, ego.y_m, ego.yaw_rad, ego.length_m, ego.width_m, vx, vy)


class EpisodeRecorder:
    """The records behind :class:`EpisodeMetrics`, for a world of one's own (a simulator
    bridge, docs/replace-a-service.md section 4): feed it every tick's ground truth and the
    command it was stepped on, and :meth:`metrics` gives the definitions above.
    ``services.world.World`` keeps the same records itself, with a faster per-tick geometry
    that skips agents too far to matter; both end in :func:`episode_metrics`, and a test
    checks that they agree."""

    def __init__(self) -> None:
        self.xs: list[float] = []
        self.ys: list[float] = []
        self.speeds: list[float] = []
        self.ttcs: list[float | None] = []
        self.clearances: list[float] = []
        self.watchdog_stops = 0
        self.lockstep_gaps = 0
        self.gap_kinds: Counter[str] = Counter()
        self.fallbacks: Counter[str] = Counter()

    def tick(self, ego: EgoState, agents: Sequence[Box] | np.ndarray) -> None:
        """One state of the episode, from tick 0 to the final one: the robot and every
        agent as they are (ground truth, not only what perception reports)."""
        self.xs.append(ego.x_m)
        self.ys.append(ego.y_m)
        self.speeds.append(ego.speed_mps)
        a = _as_array(agents)
        if not len(a):
            self.ttcs.append(None)
            return
        box = ego_box(ego)
        clearance, ttc = pair_geometry(box, a)
        best = float(front_ttc(box, a, clearance, ttc).min())
        self.ttcs.append(best if math.isfinite(best) else None)
        self.clearances.append(max(float(clearance.min()), 0.0))

    def command(self, cmd: ControlCommand | None) -> None:
        """The command a tick was stepped on; None: none came in time (the watchdog braked)."""
        if cmd is None:
            self.watchdog_stops += 1
            return
        self.lockstep_gaps += bool(cmd.lockstep_gaps)
        self.gap_kinds.update({gap_kind(g) for g in cmd.lockstep_gaps})
        if cmd.fallback is not None:
            self.fallbacks[cmd.fallback] += 1

    def metrics(
        self,
        state: str,
        end_s: float,
        events: Sequence[TriggerEvent] = (),
        decisions: Sequence[StrategyDecision] = (),
        onsets: Sequence[Onset] = (),
        road_departures: int = 0,
    ) -> EpisodeMetrics:
        """The final metrics of an episode that ended in ``state`` at sim time ``end_s``;
        ``events`` and ``decisions`` as heard on the bus, ``onsets`` the anomalies of the
        scenario (key ``"<kind>:<agent>"``, for the trigger delays)."""
        return episode_metrics(
            state,
            end_s,
            xs=self.xs,
            ys=self.ys,
            speeds=self.speeds,
            ttcs=self.ttcs,
            clearances=self.clearances,
            events=events,
            decisions=decisions,
            onsets=onsets,
            watchdog_stops=self.watchdog_stops,
            road_departures=road_departures,
            lockstep_gaps=self.lockstep_gaps,
            gap_kinds=self.gap_kinds,
            fallbacks=self.fallbacks,
        )


def episode_metrics(
    state: str,
    end_s: float,
    *,
    xs: Sequence[float],
    ys: Sequence[float],
    speeds: Sequence[float],
    ttcs: Iterable[float | None],
    clearances: Sequence[float],
    events: Sequence[TriggerEvent] = (),
    decisions: Sequence[StrategyDecision] = (),
    onsets: Sequence[Onset] = (),
    watchdog_stops: int = 0,
    road_departures: int = 0,
    lockstep_gaps: int = 0,
    gap_kinds: Mapping[str, int] | None = None,
    fallbacks: Mapping[str, int] | None = None,
) -> EpisodeMetrics:
    """An episode's :class:`EpisodeMetrics` from its per-tick records, the one assembly of
    our world (``World.metrics``) and of a world of one's own (:class:`EpisodeRecorder`)."""
    samples = [TriggerSample(e.sim_time_s + e.latency_ms / 1000.0, e.filtered) for e in events]
    return EpisodeMetrics(
        success=state == "success",
        collision=state == "collision",
        timeout=state == "timeout",
        min_ttc_s=min_ttc(ttcs),
        ftime_s=end_s,
        tlen_m=path_length(xs, ys),
        svar_mps=speed_std(speeds),
        min_distance_m=min(clearances) if clearances else None,
        triggers=len(rising_edges(samples)),
        false_triggers_per_min=false_triggers_per_min(onsets, samples, end_s),
        trigger_delays_s=trigger_delays(onsets, samples, end_s),
        strategies=strategy_counts(d.strategy.value for d in decisions),
        watchdog_stops=watchdog_stops,
        road_departures=road_departures,
        lockstep_gaps=lockstep_gaps,
        lockstep_gap_kinds=dict(sorted((gap_kinds or {}).items())),
        fallbacks=dict(sorted((fallbacks or {}).items())),
    )
