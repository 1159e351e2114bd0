"""The world: ego robot, agents, triggers, collisions, outcome and metrics, stepped at 20 Hz.

Pure and in-process (no bus): the node, the trigger-gate data pipeline, the distillation
rollouts and the experiments all drive this class directly. All mutable state lives in one
``_State`` object, so :meth:`World.snapshot` / :meth:`World.restore` are a deep copy and
stepping after a restore reproduces the original run bit for bit.
"""

from __future__ import annotations

import copy
import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from services.world import metrics as mx
from services.world.behaviours import AnomalyRecord, Behaviour, LaneFollow, StepContext, Walk
from services.world.dynamics import EgoDynState, EgoLimits, bicycle_step, slip_angle
from services.world.perception import (
    KNOWN_CONF,
    UNKNOWN_CONF,
    confidence_in_range,
    visibility,
)
from services.world.road import RoadMap, astar
from services.world.scenarios import (
    Instance,
    Scenario,
    ScenarioError,
    instantiate,
    load_scenario,
)
from shared import messages as m

if TYPE_CHECKING:  # the renderer (PIL) is imported on first use
    from services.world.render import SceneState

DT_S = 0.05
CLASS_CODES = {c: k for k, c in enumerate(m.ObjectClass)}
_NO_AGENTS = np.zeros(0, dtype=int)


@dataclass(frozen=True)
class Collision:
    time_s: float
    agent_id: int
    agent_name: str
    cls: m.ObjectClass
    x_m: float
    y_m: float


@dataclass(frozen=True)
class RoadDeparture:
    time_s: float
    x_m: float
    y_m: float
    side: Literal["left", "right"]


@dataclass(frozen=True)
class Outcome:
    state: Literal["running", "success", "collision", "timeout"]
    reason: str = ""


@dataclass(frozen=True)
class AgentTruth:
    """Privileged ground truth of one agent (for rule teachers and labelling)."""

    id: int
    name: str
    cls: m.ObjectClass
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    speed_mps: float
    length_m: float
    width_m: float
    height_m: float
    s_m: float
    d_m: float
    lane: int | None
    behaviour: str
    phase: str
    colour: int


@dataclass
class _State:
    time_s: float
    tick: int
    ego: EgoDynState
    ego_s: float
    ego_d: float
    s: np.ndarray
    d: np.ndarray
    speed: np.ndarray
    vd: np.ndarray
    yaw_rel: np.ndarray
    behaviours: list[Behaviour]
    rng: np.random.Generator
    outcome: Outcome = Outcome("running")
    collisions: list[Collision] = field(default_factory=list)
    departures: list[RoadDeparture] = field(default_factory=list)
    departed: bool = False
    still_since_s: float = 0.0
    speeds: list[float] = field(default_factory=list)
    xs: list[float] = field(default_factory=list)
    ys: list[float] = field(default_factory=list)
    ttc: list[float | None] = field(default_factory=list)
    min_dist: list[float | None] = field(default_factory=list)
    end_time_s: float | None = None

    def copy(self) -> _State:
        """An independent copy: arrays and logs copied, behaviours deep-copied (their configs
        are shared: they are never mutated), the generator state cloned."""
        out = copy.copy(self)
        for name in ("s", "d", "speed", "vd", "yaw_rel"):
            setattr(out, name, getattr(self, name).copy())
        for name in ("collisions", "departures", "speeds", "xs", "ys", "ttc", "min_dist"):
            setattr(out, name, list(getattr(self, name)))
        out.ego = copy.copy(self.ego)
        out.behaviours = [b.clone() for b in self.behaviours]
        out.rng = copy.deepcopy(self.rng)
        return out


@dataclass(frozen=True)
class WorldSnapshot:
    """An opaque, self-contained copy of the mutable world state."""

    scenario: str
    seed: int
    tick: int
    time_s: float
    state: Any


class World:
    """Embedded deterministic simulator. Build with :meth:`from_scenario`."""

    dt_s: float = DT_S

    def __init__(self, inst: Instance) -> None:
        self.instance = inst
        self.scenario: Scenario = inst.scenario
        self.seed = inst.seed
        self.road: RoadMap = inst.road
        self.limits: EgoLimits = inst.layout.ego.limits
        self.goal_s_m = inst.goal_s_m
        self.start_s_m = inst.start_s_m
        self.speed_limit_mps = inst.layout.ego.speed_limit_mps
        ag = inst.agents
        self.n = len(ag)
        self.names = [a.name for a in ag]
        self.ids = np.arange(1, self.n + 1)
        self.cls = [a.cls for a in ag]
        self.cls_code = np.array([CLASS_CODES[c] for c in self.cls], dtype=int)
        self.is_unknown = np.array([c == m.ObjectClass.UNKNOWN for c in self.cls], dtype=bool)
        self._conf_base = np.where(self.is_unknown, UNKNOWN_CONF, KNOWN_CONF)
        self.direction = np.array([a.direction for a in ag], dtype=float)
        self.length = np.array([a.length_m for a in ag], dtype=float)
        self.width = np.array([a.width_m for a in ag], dtype=float)
        self.height = np.array([a.height_m for a in ag], dtype=float)
        self.colour = np.array([a.colour for a in ag], dtype=int)
        behaviours = [a.behaviour for a in ag]
        for k, b in enumerate(behaviours):
            b.bind(int(self.ids[k]), self.names[k])
        # ego starts on the centre of its lane, aligned with the road
        lane = self.road.lanes[inst.ego_lane]
        x, y, h = self.road.to_xy(np.array([inst.start_s_m]), np.array([lane.d_m]))
        ego = EgoDynState(float(x[0]), float(y[0]), float(h[0]), inst.ego_speed_mps)
        self._st = _State(
            time_s=0.0,
            tick=0,
            ego=ego,
            ego_s=inst.start_s_m,
            ego_d=lane.d_m,
            s=np.array([a.s_m for a in ag], dtype=float),
            d=np.array([a.d_m for a in ag], dtype=float),
            speed=np.array([a.speed_mps for a in ag], dtype=float),
            vd=np.zeros(self.n),
            yaw_rel=np.array([a.yaw_rel_rad for a in ag], dtype=float),
            behaviours=behaviours,
            rng=np.random.default_rng(inst.seed + 7919),
        )
        self._pose_cache: tuple[np.ndarray, tuple[np.ndarray, ...]] | None = None
        # static helpers of the leader search (agents + the ego as the last entity)
        L_all = np.append(self.length, self.limits.length_m)
        W_all = np.append(self.width, self.limits.width_m)
        self._Lsum = (L_all[None, :] + self.length[:, None]) / 2
        self._Wsum = (W_all[None, :] + self.width[:, None]) / 2 + 0.2
        self._S = np.empty(self.n + 1)
        self._D = np.empty(self.n + 1)
        self._VS = np.empty(self.n + 1)
        self._rows = np.arange(self.n)
        self._diag = (self._rows, self._rows)
        self._radius = np.hypot(self.length, self.width) / 2
        self._radius_l: list[float] = self._radius.tolist()
        self._ids_l: list[int] = self.ids.tolist()
        self._length_l: list[float] = self.length.tolist()
        self._width_l: list[float] = self.width.tolist()
        self._ego_radius = math.hypot(self.limits.length_m, self.limits.width_m) / 2
        self._route = self._build_route(inst)
        self._renderer: Any = None
        self._overlap = np.zeros(0, dtype=int)
        self._objects_cache: tuple[np.ndarray, m.ObjectList] | None = None
        self._dist_cache: tuple[np.ndarray, EgoDynState, np.ndarray] | None = None
        self._ref_heading_last: tuple[float, float] | None = None
        self._log_tick()

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_scenario(cls, name_or_path: str | Path | Scenario, seed: int) -> World:
        """Load (and validate) a scenario and draw it with ``seed``.

        A draw the field checks could not foresee (say, a route that the map cannot hold for
        this seed) raises ScenarioError naming the file and the seed, not a traceback from deep
        inside the simulator.
        """
        sc = name_or_path if isinstance(name_or_path, Scenario) else load_scenario(name_or_path)
        try:
            return cls(instantiate(sc, int(seed)))
        except ScenarioError:
            raise
        except Exception as exc:  # any failure of the draw is the file's
            where = sc.source or sc.name
            raise ScenarioError(
                f"{where}: seed {seed} draws a world the simulator cannot build: "
                f"{type(exc).__name__}: {exc}"
            ) from exc

    def _build_route(self, inst: Instance) -> m.Route:
        road = self.road
        nodes = astar(
            road,
            road.node_at(inst.ego_lane, inst.start_s_m),
            road.node_at(inst.goal_lane, inst.goal_s_m),
        )
        self.route_nodes = nodes
        s = np.arange(max(0.0, inst.start_s_m - 5.0), min(road.length_m, inst.goal_s_m + 15.0), 1.0)
        seg_lane = {n.seg: n.lane for n in nodes}
        first, last = nodes[0], nodes[-1]
        d = np.empty_like(s)
        for k, sk in enumerate(s):
            seg = int(sk // road.segment_m)
            # a lane change on the edge seg -> seg + 1 is driven across segment seg, so the
            # route is in the next node's lane when that node's segment starts
            lane_now = seg_lane.get(seg, first.lane if seg < first.seg else last.lane)
            lane_next = seg_lane.get(seg + 1, lane_now)
            d_now, d_next = road.lanes[lane_now].d_m, road.lanes[lane_next].d_m
            u = (sk - seg * road.segment_m) / road.segment_m
            d[k] = d_now + (d_next - d_now) * (3 * u**2 - 2 * u**3)
        x, y, _ = road.to_xy(s, d)
        pts = [
            m.RoutePoint(
                x_m=float(x[k]),
                y_m=float(y[k]),
                left_bound_m=max(road.drivable_left_m - float(d[k]), 0.05),
                right_bound_m=max(float(d[k]) - road.drivable_right_m, 0.05),
                speed_limit_mps=self.speed_limit_mps,
            )
            for k in range(len(s))
        ]
        return m.Route(
            sim_time_s=0.0,
            route_id=f"{self.scenario.name}:{self.seed}",
            lane_width_m=road.lanes[inst.ego_lane].width_m,
            points=pts,
        )

    # --- simple accessors -----------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._st.time_s

    @property
    def tick(self) -> int:
        return self._st.tick

    @property
    def outcome(self) -> Outcome:
        return self._st.outcome

    @property
    def done(self) -> bool:
        return self._st.outcome.state != "running"

    @property
    def collisions(self) -> list[Collision]:
        return list(self._st.collisions)

    @property
    def road_departures(self) -> list[RoadDeparture]:
        return list(self._st.departures)

    @property
    def anomalies(self) -> list[AnomalyRecord]:
        return [b.anomaly for b in self._st.behaviours if b.anomaly is not None]

    @property
    def ego_s_m(self) -> float:
        """Ego progress along the road reference (m)."""
        return self._st.ego_s

    @property
    def progress(self) -> float:
        """Fraction of the route driven, 0..1."""
        span = self.goal_s_m - self.start_s_m
        return float(min(max((self._st.ego_s - self.start_s_m) / span, 0.0), 1.0))

    def route(self) -> m.Route:
        return self._route.model_copy(update={"sim_time_s": self._st.time_s})

    # --- poses --------------------------------------------------------------------------
    def _poses(self) -> tuple[np.ndarray, ...]:
        """World x, y, yaw, vx, vy of all agents (cached per tick)."""
        st = self._st
        if self._pose_cache is not None and self._pose_cache[0] is st.s:
            return self._pose_cache[1]
        x, y, h, ch, sh = self.road.to_xy_cs(st.s, st.d)
        yaw = h + st.yaw_rel
        vs = self.direction * st.speed
        vx = vs * ch - st.vd * sh
        vy = vs * sh + st.vd * ch
        self._pose_cache = (st.s, (x, y, yaw, vx, vy))
        return x, y, yaw, vx, vy

    def ego_box(self) -> mx.Box:
        """The ego footprint with its centre's velocity (along yaw + slip angle, as the
        bicycle model moves it: a steering robot does not move along its heading)."""
        e = self._st.ego
        course = e.yaw_rad + slip_angle(e.steer_rad)
        return mx.Box(
            e.x_m,
            e.y_m,
            e.yaw_rad,
            self.limits.length_m,
            self.limits.width_m,
            e.speed_mps * math.cos(course),
            e.speed_mps * math.sin(course),
        )

    def agent_array(self) -> np.ndarray:
        """(N, 7) x, y, yaw, length, width, vx, vy (the layout :mod:`metrics` takes)."""
        x, y, yaw, vx, vy = self._poses()
        return np.stack([x, y, yaw, self.length, self.width, vx, vy], axis=1)

    @property
    def agents(self) -> list[AgentTruth]:
        st = self._st
        x, y, yaw, vx, vy = self._poses()
        out = []
        for k in range(self.n):
            lane = self.road.lane_at(float(st.d[k]))
            b = st.behaviours[k]
            out.append(
                AgentTruth(
                    id=int(self.ids[k]),
                    name=self.names[k],
                    cls=self.cls[k],
                    x_m=float(x[k]),
                    y_m=float(y[k]),
                    yaw_rad=float(yaw[k]),
                    vx_mps=float(vx[k]),
                    vy_mps=float(vy[k]),
                    speed_mps=float(math.hypot(vx[k], vy[k])),
                    length_m=float(self.length[k]),
                    width_m=float(self.width[k]),
                    height_m=float(self.height[k]),
                    s_m=float(st.s[k]),
                    d_m=float(st.d[k]),
                    lane=None if lane is None else lane.index,
                    behaviour=b.kind,
                    phase=b.phase,
                    colour=int(self.colour[k]),
                )
            )
        return out

    # --- stepping -------------------------------------------------------------------------
    def _leaders(self, ego_vs: float) -> tuple[np.ndarray, np.ndarray]:
        """Gap to, and speed of, the nearest entity ahead in each agent's lane corridor."""
        st = self._st
        n = self.n
        S, D, VS = self._S, self._D, self._VS
        S[:n], S[n] = st.s, st.ego_s
        D[:n], D[n] = st.d, st.ego_d
        np.multiply(self.direction, st.speed, out=VS[:n])
        VS[n] = ego_vs
        rel = (S[None, :] - st.s[:, None]) * self.direction[:, None]
        lat = np.abs(D[None, :] - st.d[:, None]) < self._Wsum
        valid = (rel > 0) & lat  # an agent's own entry has rel == 0: never its own leader
        gap = np.where(valid, rel - self._Lsum, np.inf)
        j = np.argmin(gap, axis=1)
        g = gap[self._rows, j]
        lead_v = np.where(np.isfinite(g), self.direction * VS[j], 0.0)
        return g, lead_v

    def step(self, speed_mps: float, steer_rad: float) -> None:
        """Advance one tick (dt_s) with the commanded speed and steering; no-op once done."""
        st = self._st
        if st.outcome.state != "running":
            return
        t = st.time_s
        # agents act on the state at time t
        if self.n:
            x, y, _, _, _ = self._poses()
            ego_vs = st.ego.speed_mps * math.cos(st.ego.yaw_rad - self._ref_heading(st.ego_s))
            gap, lead_v = self._leaders(ego_vs)
            ctx = StepContext(
                time_s=t,
                dt_s=self.dt_s,
                ego_x=st.ego.x_m,
                ego_y=st.ego.y_m,
                ego_s=st.ego_s,
                ego_d=st.ego_d,
                ego_speed=st.ego.speed_mps,
                ego_length=self.limits.length_m,
                s=st.s,
                d=st.d,
                speed=st.speed,
                vd=st.vd,
                direction=self.direction,
                length=self.length,
                width=self.width,
                x=x,
                y=y,
                gap=gap,
                lead_speed=lead_v,
                road=self.road,
            )
            # plain lane followers and walkers (most agents) take a float fast path: the same
            # arithmetic as their act(), without the per-agent array indexing
            speed_l, gap_l, lead_l = st.speed.tolist(), gap.tolist(), lead_v.tolist()
            acc_l = [0.0] * self.n
            vd_l = [0.0] * self.n
            dt = self.dt_s
            for k, b in enumerate(st.behaviours):
                kind = type(b)
                if kind is LaneFollow:
                    acc_l[k] = b.idm.accel_of(speed_l[k], gap_l[k], lead_l[k])
                elif kind is Walk:
                    acc_l[k] = b.accel_of(speed_l[k], dt)
                else:
                    acc_l[k], vd_l[k] = b.act(ctx, k)
            acc = np.array(acc_l, dtype=float)
            vd = np.array(vd_l, dtype=float)
            speed = np.maximum(st.speed + acc * self.dt_s, 0.0)
            st.s = st.s + self.direction * speed * self.dt_s
            st.d = st.d + vd * self.dt_s
            moving = (speed > 0.05) | (np.abs(vd) > 0.05)
            st.yaw_rel = np.where(moving, np.arctan2(vd, self.direction * speed), st.yaw_rel)
            st.speed, st.vd = speed, vd
        # ego
        st.ego = bicycle_step(st.ego, float(speed_mps), float(steer_rad), self.dt_s, self.limits)
        st.ego_s, st.ego_d, _ = self.road.to_sd(st.ego.x_m, st.ego.y_m, st.ego_s)
        st.time_s = round(t + self.dt_s, 10)
        st.tick += 1
        self._pose_cache = None
        self._log_tick()
        self._check_outcome()

    def _ref_heading(self, s: float) -> float:
        # asked twice per tick at the same s (outcome check, then the next step): keep one
        last = self._ref_heading_last
        if last is not None and last[0] == s:
            return last[1]
        h = float(np.interp(s, self.road.ref_s, self.road.ref_heading))
        self._ref_heading_last = (s, h)
        return h

    def _log_tick(self) -> None:
        """Record speed, position, TTC and clearance of this tick (and the overlap for
        :meth:`_check_outcome`).

        The values are exactly those of one :func:`metrics.pair_geometry` pass over the agents
        near enough to matter (circle bound vs. the TTC horizon; the others' centre distance
        minus both radii stands in for their clearance), but only the agents that can decide
        the minimum TTC or clearance of the tick get the exact separating-axis computation
        (:func:`metrics.pair_geometry_row`, bit-identical); see :meth:`_exact_rows`.
        """
        st = self._st
        e = st.ego
        st.speeds.append(e.speed_mps)
        st.xs.append(e.x_m)
        st.ys.append(e.y_m)
        self._overlap = _NO_AGENTS
        if not self.n:
            st.ttc.append(None)
            st.min_dist.append(None)
            return
        ego = self.ego_box()
        x, y, _, vx, vy = self._poses()
        dx, dy = x - e.x_m, y - e.y_m
        dist = np.hypot(dx, dy)
        self._dist_cache = (st.s, e, dist)
        bound = dist - self._radius - self._ego_radius
        vrel = np.hypot(vx - ego.vx_mps, vy - ego.vy_mps)
        near = np.nonzero(bound <= vrel * mx.TTC_HORIZON_S + 0.5)[0]
        clearance = bound.tolist()
        best = math.inf
        if len(near):
            best, overlap = self._exact_rows(ego, near.tolist(), dx, dy, clearance)
            if overlap:
                self._overlap = np.array(overlap, dtype=int)
        st.ttc.append(best if math.isfinite(best) else None)
        st.min_dist.append(max(min(clearance), 0.0))

    def _exact_rows(
        self, ego: mx.Box, near: list[int], dx: np.ndarray, dy: np.ndarray, clearance: list[float]
    ) -> tuple[float, list[int]]:
        """Min front/crossing TTC and the overlapping agents among ``near``; writes the near
        agents' clearances into ``clearance`` (exact, or a stand-in above the minimum).

        Skipping is proven, not heuristic: on each ego axis an agent's projected gap is at
        least ``g`` = |centre offset| - ego half extent - agent circumradius (- 1e-6, far
        above rounding), so its clearance is >= max(g) and, when it is skipped, the stand-in
        max(g) stays above the minimum. A positive gap that does not close at the projected
        relative rate (the same float, bit for bit, that the exact test uses) means no TTC;
        one that closes needs at least g / |rate|. Agents are taken in order of these bounds
        and the scan stops at the first bound above the best exact value (or the horizon).
        Exact TTCs are never -0.0, so the float ``min`` here equals numpy's.
        """
        x, y, yaw, vx, vy = self._poses()
        c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
        hl_e, hw_e = self.limits.length_m / 2, self.limits.width_m / 2
        evx, evy = ego.vx_mps, ego.vy_mps
        dx_l, dy_l, vx_l, vy_l = dx.tolist(), dy.tolist(), vx.tolist(), vy.tolist()
        rad_l = self._radius_l
        inf = math.inf
        # the minimum clearance over the agents that are not near (their circle bound)
        is_near = [False] * self.n
        for k in near:
            is_near[k] = True
        low = min([b for b, nr in zip(clearance, is_near, strict=True) if not nr], default=inf)
        rows = []  # (ttc bound, clearance bound, ahead (in the direction of travel), agent)
        back = mx.reversing(ego)
        for k in near:
            ddx, ddy = dx_l[k], dy_l[k]
            lon = ddx * c + ddy * s
            lat = ddy * c - ddx * s
            g_lon = abs(lon) - hl_e - rad_l[k] - 1e-6
            g_lat = abs(lat) - hw_e - rad_l[k] - 1e-6
            rvx, rvy = vx_l[k] - evx, vy_l[k] - evy
            tlb = 0.0
            if g_lon > 0.0:
                rate = c * rvx + s * rvy
                if rate < -1e-12 if lon > 0.0 else rate > 1e-12:
                    tlb = g_lon / abs(rate) * (1.0 - 1e-9)
                else:
                    tlb = inf
            if g_lat > 0.0 and tlb < inf:
                rate = -s * rvx + c * rvy
                if rate < -1e-12 if lat > 0.0 else rate > 1e-12:
                    t = g_lat / abs(rate) * (1.0 - 1e-9)
                    if t > tlb:
                        tlb = t
                else:
                    tlb = inf
            lb = g_lon if g_lon > g_lat else g_lat
            clearance[k] = lb
            rows.append((tlb, lb, lon < 0.0 if back else lon > 0.0, k))
        cos_sin: tuple[list[float], list[float]] | None = None
        exact: dict[int, tuple[float, float]] = {}

        def compute(k: int) -> tuple[float, float]:
            nonlocal cos_sin
            if cos_sin is None:
                cos_sin = (np.cos(yaw).tolist(), np.sin(yaw).tolist())
            res = mx.pair_geometry_row(
                ego,
                float(x[k]),
                float(y[k]),
                cos_sin[0][k],
                cos_sin[1][k],
                float(self.length[k]),
                float(self.width[k]),
                float(vx[k]),
                float(vy[k]),
            )
            exact[k] = res
            clearance[k] = res[0]
            return res

        # TTC: agents ahead, or possibly overlapping (lb <= 0: always exact)
        best = inf
        horizon = mx.TTC_HORIZON_S
        rows.sort(key=lambda row: row[0])
        for tlb, lb, ahead, k in rows:
            if lb <= 0.0:
                clr, t = compute(k)
                if (ahead or clr <= 0) and t < best:
                    best = t
            elif tlb > (best if best < horizon else horizon):
                break
            elif ahead:
                t = compute(k)[1]
                if t < best:
                    best = t
        # clearance: every stand-in must stay above the minimum of the exact values and the
        # circle bounds of the agents that are not near
        for clr, _ in exact.values():
            if clr < low:
                low = clr
        rows.sort(key=lambda row: row[1])
        for _, lb, _, k in rows:
            if lb > low:
                break
            if k not in exact:
                clr = compute(k)[0]
                if clr < low:
                    low = clr
        overlap = [k for k in near if k in exact and exact[k][0] <= 0.0]
        return best, overlap

    def _check_outcome(self) -> None:
        st = self._st
        e = st.ego
        t = st.time_s
        if len(self._overlap):
            x, y, _, _, _ = self._poses()
            for k in self._overlap:
                st.collisions.append(
                    Collision(
                        t, int(self.ids[k]), self.names[k], self.cls[k], float(x[k]), float(y[k])
                    )
                )
            c = st.collisions[-1]
            self._finish(
                "collision",
                f"collision with {c.cls.value} #{c.agent_id} '{c.agent_name}' at "
                f"({c.x_m:.1f}, {c.y_m:.1f}) t={t:.2f}s",
            )
            return
        # road departure (any footprint corner outside the drivable carriageway)
        rel = e.yaw_rad - self._ref_heading(st.ego_s)
        hl, hw = self.limits.length_m / 2, self.limits.width_m / 2
        cd = [
            st.ego_d + lx * math.sin(rel) + ly * math.cos(rel)
            for lx, ly in ((hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw))
        ]
        side = (
            "left"
            if max(cd) > self.road.drivable_left_m
            else "right"
            if min(cd) < self.road.drivable_right_m
            else None
        )
        if side is not None and not st.departed:
            st.departures.append(RoadDeparture(t, e.x_m, e.y_m, side))
        st.departed = side is not None
        # goal, time limit, stagnation
        if st.ego_s >= self.goal_s_m:
            self._finish("success", f"goal reached at t={t:.2f}s")
            return
        if abs(e.speed_mps) > 0.1:  # backing up is moving too
            st.still_since_s = t
        if t >= self.scenario.time_limit_s - 1e-9:
            self._finish("timeout", f"time limit {self.scenario.time_limit_s:.0f}s reached")
        elif t - st.still_since_s >= self.scenario.stagnation_s:
            self._finish("timeout", f"stagnation: stopped for {self.scenario.stagnation_s:.0f}s")

    def _finish(self, state: Literal["success", "collision", "timeout"], reason: str) -> None:
        self._st.outcome = Outcome(state, reason)
        self._st.end_time_s = self._st.time_s  # (an anomaly still on counts to here)

    def abort(self, reason: str) -> None:
        """End the episode from outside (e.g. the node's watchdog policy); counts as timeout."""
        if not self.done:
            self._finish("timeout", reason)

    # --- sensors ----------------------------------------------------------------------------
    def ego_state(self) -> m.EgoState:
        e = self._st.ego
        lim = self.limits
        return m.EgoState(
            sim_time_s=self._st.time_s,
            tick=self._st.tick,
            x_m=e.x_m,
            y_m=e.y_m,
            yaw_rad=e.yaw_rad,
            speed_mps=e.speed_mps,
            steer_rad=e.steer_rad,
            accel_mps2=e.accel_mps2,
            wheelbase_m=lim.wheelbase_m,
            length_m=lim.length_m,
            width_m=lim.width_m,
        )

    def perceive_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices (into the agent arrays) of the perceived agents and their confidences."""
        if self.n == 0:
            return np.zeros(0, dtype=int), np.zeros(0)
        x, y, yaw, _, _ = self._poses()
        e = self._st.ego
        cached = self._dist_cache
        if cached is not None and cached[0] is self._st.s and cached[1] is e:
            dist = cached[2]  # the same np.hypot of the same floats, from _log_tick
        else:
            dist = np.hypot(x - e.x_m, y - e.y_m)
        rng_m = self.scenario.perception_range_m
        cand = np.nonzero(dist <= rng_m)[0]
        if len(cand) == 0:
            return cand, np.zeros(0)
        dist_c = dist[cand]
        vis = visibility(
            e.x_m,
            e.y_m,
            x[cand],
            y[cand],
            yaw[cand],
            self.length[cand],
            self.width[cand],
            dist=dist_c,
        )
        conf = confidence_in_range(self._conf_base[cand], dist_c, vis, rng_m)
        seen = vis >= 0.25
        return cand[seen], conf[seen].round(4)  # ndarray.round is what np.round calls

    def perceive(self) -> m.ObjectList:
        """Tracked objects within range and not occluded (see services.world.perception)."""
        st = self._st
        cached = self._objects_cache
        if cached is not None and cached[0] is st.s and cached[1].tick == st.tick:
            return cached[1]
        idx, conf = self.perceive_arrays()
        objs: list[dict[str, Any]] = []
        if len(idx):
            x, y, yaw, vx, vy = (a.tolist() for a in self._poses())
            cls, ids, length, width = self.cls, self._ids_l, self._length_l, self._width_l
            objs = [
                {
                    "id": ids[k],
                    "cls": cls[k],
                    "x_m": x[k],
                    "y_m": y[k],
                    "yaw_rad": yaw[k],
                    "vx_mps": vx[k],
                    "vy_mps": vy[k],
                    "length_m": length[k],
                    "width_m": width[k],
                    "confidence": c,
                }
                for k, c in zip(idx.tolist(), conf.tolist(), strict=True)
            ]
        # one validation call for the whole list (validated all the same, ~2x cheaper than
        # one constructor call per object)
        out = m.ObjectList.model_validate(
            {"sim_time_s": st.time_s, "tick": st.tick, "objects": objs}
        )
        self._objects_cache = (st.s, out)
        return out

    def _get_renderer(self):
        if self._renderer is None:
            from services.world.render import Renderer

            self._renderer = Renderer(self)
        return self._renderer

    def render_camera(self, width: int = 320, height: int = 240) -> np.ndarray:
        """Front pinhole camera image (H, W, 3) uint8."""
        return self._get_renderer().camera(width, height)

    def camera_scene(self) -> SceneState:
        """This tick's camera inputs, kept to render the frame later (camera queryable)."""
        return self._get_renderer().scene()

    def camera_frame(
        self,
        width: int = 320,
        height: int = 240,
        quality: int = 80,
        scene: SceneState | None = None,
    ) -> m.CameraFrame:
        """The camera image as a JPEG CameraFrame message of this tick, or of the tick
        ``scene`` was taken at (the same bytes as rendering it then)."""
        r = self._get_renderer()
        scene = scene or r.scene()
        return m.CameraFrame(
            sim_time_s=scene.time_s,
            tick=scene.tick,
            encoding="jpeg",
            width=width,
            height=height,
            data=r.camera_jpeg(width, height, quality, scene),
            fov_deg=r.fov_deg,
            camera_height_m=r.cam_height_m,
        )

    def render_bev(
        self, px_per_m: float = 6.0, around_ego_m: float | None = None, show_route: bool = True
    ) -> np.ndarray:
        """Bird's-eye image (H, W, 3) uint8 of the map, agents, ego and route."""
        return self._get_renderer().bev(px_per_m, around_ego_m, show_route)

    # --- snapshot ---------------------------------------------------------------------------
    def snapshot(self) -> WorldSnapshot:
        self._pose_cache = None
        return WorldSnapshot(
            self.scenario.name, self.seed, self._st.tick, self._st.time_s, self._st.copy()
        )

    def restore(self, snap: WorldSnapshot) -> None:
        if snap.scenario != self.scenario.name or snap.seed != self.seed:
            raise ValueError(
                f"snapshot of {snap.scenario}/{snap.seed} cannot restore {self.scenario.name}/"
                f"{self.seed}"
            )
        self._st = snap.state.copy()
        self._pose_cache = None
        self._objects_cache = None

    def state_digest(self) -> str:
        """SHA-256 of the full dynamic state: equal digests mean identical worlds."""
        st = self._st
        h = hashlib.sha256()
        e = st.ego
        h.update(
            np.array(
                [st.time_s, st.tick, e.x_m, e.y_m, e.yaw_rad, e.speed_mps, e.steer_rad]
            ).tobytes()
        )
        for a in (st.s, st.d, st.speed, st.vd, st.yaw_rel):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update("|".join(b.phase for b in st.behaviours).encode())
        return h.hexdigest()

    # --- metrics ----------------------------------------------------------------------------
    def metrics(
        self,
        trigger_events: Sequence[m.TriggerEvent] = (),
        decisions: Sequence[m.StrategyDecision] = (),
        watchdog_stops: int = 0,
        lockstep_gaps: int = 0,
        fallbacks: Mapping[str, int] | None = None,
        gap_kinds: Mapping[str, int] | None = None,
    ) -> m.EpisodeMetrics:
        """Episode metrics so far (final once ``done``); see services.world.metrics."""
        st = self._st
        return mx.episode_metrics(
            st.outcome.state,
            st.end_time_s if st.end_time_s is not None else st.time_s,
            xs=st.xs,
            ys=st.ys,
            speeds=st.speeds,
            ttcs=st.ttc,
            clearances=[v for v in st.min_dist if v is not None],
            events=trigger_events,
            decisions=decisions,
            onsets=[mx.Onset(a.key, a.onset_s, a.end_s) for a in self.anomalies],
            watchdog_stops=watchdog_stops,
            road_departures=len(st.departures),
            lockstep_gaps=lockstep_gaps,
            gap_kinds=gap_kinds,
            fallbacks=fallbacks,
        )
