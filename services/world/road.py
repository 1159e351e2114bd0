"""Road map: a reference polyline with lanes (polylines, widths, directions), sidewalks,
crosswalks and a lane graph searched by A*.

Every lane is an offset of one reference line, so all agents share one road frame
(s along the reference, d to the left of it). Cut-ins and crossings are then a change of d,
and the global pose follows from the reference polyline.
"""

from __future__ import annotations

import bisect
import heapq
import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Lane:
    """One lane: centre offset ``d_m`` from the reference, width and travel direction (+1/-1)."""

    index: int
    d_m: float
    width_m: float
    direction: int
    speed_limit_mps: float

    @property
    def left_m(self) -> float:
        return self.d_m + self.width_m / 2.0

    @property
    def right_m(self) -> float:
        return self.d_m - self.width_m / 2.0


@dataclass(frozen=True)
class Sidewalk:
    side: str  # "left" or "right"
    inner_d_m: float
    outer_d_m: float

    @property
    def centre_d_m(self) -> float:
        return (self.inner_d_m + self.outer_d_m) / 2.0


@dataclass(frozen=True)
class Crosswalk:
    s_m: float
    width_m: float = 3.0


@dataclass(frozen=True)
class LaneNode:
    lane: int
    seg: int


@dataclass
class RoadMap:
    """The static map. ``ref_xy`` is the reference polyline sampled every ~1 m."""

    name: str
    ref_s: np.ndarray
    ref_xy: np.ndarray
    ref_heading: np.ndarray
    lanes: list[Lane]
    sidewalks: list[Sidewalk]
    crosswalks: list[Crosswalk]
    segment_m: float = 20.0
    shoulder_m: float = 0.0
    graph: dict[LaneNode, list[tuple[LaneNode, float]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.graph:
            self.graph = build_lane_graph(self)
        self._hx = np.cos(self.ref_heading)
        self._hy = np.sin(self.ref_heading)
        # contiguous columns for np.interp (a strided column is copied on every call)
        self._ref_x = np.ascontiguousarray(self.ref_xy[:, 0])
        self._ref_y = np.ascontiguousarray(self.ref_xy[:, 1])
        # plain-float copies for the per-tick scalar look-ups (to_sd)
        self._s_l: list[float] = self.ref_s.tolist()
        self._x_l: list[float] = self.ref_xy[:, 0].tolist()
        self._y_l: list[float] = self.ref_xy[:, 1].tolist()
        self._hx_l: list[float] = self._hx.tolist()
        self._hy_l: list[float] = self._hy.tolist()
        self._h_l: list[float] = self.ref_heading.tolist()

    # --- geometry -----------------------------------------------------------------------
    @property
    def length_m(self) -> float:
        return float(self.ref_s[-1])

    @property
    def road_left_m(self) -> float:
        return max(lane.left_m for lane in self.lanes)

    @property
    def road_right_m(self) -> float:
        return min(lane.right_m for lane in self.lanes)

    @property
    def drivable_left_m(self) -> float:
        return self.road_left_m + self.shoulder_m

    @property
    def drivable_right_m(self) -> float:
        return self.road_right_m - self.shoulder_m

    def lane(self, index: int) -> Lane:
        return self.lanes[index]

    def lane_at(self, d_m: float) -> Lane | None:
        for lane in self.lanes:
            if lane.right_m <= d_m < lane.left_m:
                return lane
        return None

    def to_xy(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road frame (s, d) -> world (x, y) and reference heading, vectorised."""
        x, y, h, _, _ = self.to_xy_cs(s, d)
        return x, y, h

    def to_xy_cs(
        self, s: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`to_xy` plus cos and sin of the reference heading (computed there anyway)."""
        s = np.asarray(s, dtype=float)
        d = np.asarray(d, dtype=float)
        x = np.interp(s, self.ref_s, self._ref_x)
        y = np.interp(s, self.ref_s, self._ref_y)
        h = np.interp(s, self.ref_s, self.ref_heading)
        # beyond the ends: extrapolate straight
        if ((s < self._s_l[0]) | (s > self._s_l[-1])).any():
            lo = s < self.ref_s[0]
            hi = s > self.ref_s[-1]
            h0, h1 = self.ref_heading[0], self.ref_heading[-1]
            x = np.where(lo, self.ref_xy[0, 0] + (s - self.ref_s[0]) * math.cos(h0), x)
            y = np.where(lo, self.ref_xy[0, 1] + (s - self.ref_s[0]) * math.sin(h0), y)
            x = np.where(hi, self.ref_xy[-1, 0] + (s - self.ref_s[-1]) * math.cos(h1), x)
            y = np.where(hi, self.ref_xy[-1, 1] + (s - self.ref_s[-1]) * math.sin(h1), y)
        ch, sh = np.cos(h), np.sin(h)
        return x - d * sh, y + d * ch, h, ch, sh

    def to_sd(self, x: float, y: float, hint_s: float | None = None) -> tuple[float, float, float]:
        """World point -> (s, d, reference heading); searches near ``hint_s`` when given.

        Plain float arithmetic on float copies of the polyline (it runs every tick): the same
        IEEE operations as the array form, so the same bits."""
        xs, ys = self._x_l, self._y_l
        last = len(xs) - 1
        if hint_s is None:
            lo, hi = 0, last
        else:
            k = bisect.bisect_left(self._s_l, hint_s)  # == np.searchsorted(ref_s, hint_s)
            lo, hi = max(0, k - 8), min(last, k + 8)
        x, y = float(x), float(y)
        k, best = lo, math.inf
        for j in range(lo, hi + 1):  # first index of the smallest squared distance (argmin)
            dx, dy = x - xs[j], y - ys[j]
            q = dx * dx + dy * dy
            if q < best:
                k, best = j, q
        # project on the segment k -> k+1 (or k-1 -> k at the end)
        k0 = min(k, last - 1)
        if k > 0:
            # choose the neighbouring segment the point falls on
            px, py = x - xs[k], y - ys[k]
            if px * self._hx_l[k] + py * self._hy_l[k] < 0:
                k0 = k - 1
        hx, hy = self._hx_l[k0], self._hy_l[k0]
        px, py = x - xs[k0], y - ys[k0]
        along = px * hx + py * hy
        lat = -px * hy + py * hx
        return self._s_l[k0] + along, lat, self._h_l[k0]

    def lane_polyline(
        self, index: int, s0: float = 0.0, s1: float | None = None, step_m: float = 1.0
    ) -> np.ndarray:
        """Centreline of a lane as (N, 2) world points between s0 and s1."""
        s1 = self.length_m if s1 is None else s1
        s = np.arange(s0, s1 + 1e-9, step_m)
        x, y, _ = self.to_xy(s, np.full_like(s, self.lanes[index].d_m))
        return np.stack([x, y], axis=1)

    # --- routing ------------------------------------------------------------------------
    def node_at(self, lane: int, s_m: float) -> LaneNode:
        seg = int(min(max(s_m, 0.0), self.length_m - 1e-6) // self.segment_m)
        return LaneNode(lane, seg)

    def node_centre(self, node: LaneNode) -> tuple[float, float]:
        s = (node.seg + 0.5) * self.segment_m
        x, y, _ = self.to_xy(np.array([s]), np.array([self.lanes[node.lane].d_m]))
        return float(x[0]), float(y[0])


LANE_CHANGE_PENALTY_M = 10.0


def build_lane_graph(road: RoadMap) -> dict[LaneNode, list[tuple[LaneNode, float]]]:
    """Nodes are lane segments; edges go to the next segment of the same lane (cost: length)
    or of an adjacent same-direction lane (cost: length + a lane-change penalty)."""
    nseg = max(1, math.ceil(road.length_m / road.segment_m))
    graph: dict[LaneNode, list[tuple[LaneNode, float]]] = {}
    for lane in road.lanes:
        for seg in range(nseg):
            node = LaneNode(lane.index, seg)
            nxt = seg + lane.direction
            out: list[tuple[LaneNode, float]] = []
            if 0 <= nxt < nseg:
                out.append((LaneNode(lane.index, nxt), road.segment_m))
                for other in road.lanes:
                    adjacent = abs(abs(other.d_m - lane.d_m) - (other.width_m + lane.width_m) / 2)
                    if (
                        other.index != lane.index
                        and other.direction == lane.direction
                        and adjacent < 1e-6
                    ):
                        out.append(
                            (LaneNode(other.index, nxt), road.segment_m + LANE_CHANGE_PENALTY_M)
                        )
            graph[node] = out
    return graph


class NoRouteError(ValueError):
    pass


def astar(road: RoadMap, start: LaneNode, goal: LaneNode) -> list[LaneNode]:
    """A* over the lane graph with the straight-line distance as the admissible heuristic."""

    def h(n: LaneNode) -> float:
        ax, ay = road.node_centre(n)
        bx, by = road.node_centre(goal)
        return math.hypot(ax - bx, ay - by) * 0.999

    open_: list[tuple[float, int, LaneNode]] = [(h(start), 0, start)]
    g: dict[LaneNode, float] = {start: 0.0}
    came: dict[LaneNode, LaneNode] = {}
    count = 0
    while open_:
        _, _, node = heapq.heappop(open_)
        if node == goal:
            path = [node]
            while node in came:
                node = came[node]
                path.append(node)
            return path[::-1]
        for nxt, cost in road.graph.get(node, []):
            ng = g[node] + cost
            if ng < g.get(nxt, math.inf):
                g[nxt] = ng
                came[nxt] = node
                count += 1
                heapq.heappush(open_, (ng + h(nxt), count, nxt))
    raise NoRouteError(f"no route from {start} to {goal} on map {road.name!r}")


def make_reference(
    length_m: float, bend_rad: float, step_m: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A reference line from the origin heading +x with a smooth bend of ``bend_rad`` in the
    middle third (heading follows a smoothstep), sampled every ``step_m``."""
    s = np.arange(0.0, length_m + 1e-9, step_m)
    u = np.clip((s / length_m - 1 / 3) * 3, 0.0, 1.0)
    heading = bend_rad * (3 * u**2 - 2 * u**3)
    xy = np.zeros((len(s), 2))
    mid_h = (heading[1:] + heading[:-1]) / 2
    ds = np.diff(s)
    xy[1:, 0] = np.cumsum(ds * np.cos(mid_h))
    xy[1:, 1] = np.cumsum(ds * np.sin(mid_h))
    return s, xy, heading
