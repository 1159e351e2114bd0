"""A simple scripted ego driver for rendering gate data and benchmarking the trigger.

Pure pursuit on the route centreline at a fraction of the speed limit, with a
constant-time-gap car-following rule on the nearest perceived object in the path (so the
robot slows behind braking cars instead of ploughing through them), and a lane change
around anything standing still in its path when the road has room (so an episode goes on
past a static obstacle or a stopped car and its later events happen). It is deliberately
not the MPC: the trigger must be evaluable without the controller. Pure: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.messages import EgoState, ObjectClass, ObjectList, Route


@dataclass(frozen=True)
class DriverConfig:
    speed_scale: float = 0.9  # fraction of the route speed limit
    lookahead_min_m: float = 3.0
    lookahead_s: float = 1.0
    time_gap_s: float = 1.2
    standstill_m: float = 2.5
    decel_mps2: float = 2.5
    max_steer_rad: float = 0.5
    avoid_gap_m: float = 14.0  # change lanes around a standing object closer than this


class ScriptedDriver:
    def __init__(self, route: Route, cfg: DriverConfig | None = None) -> None:
        self.cfg = cfg or DriverConfig()
        self.xy = np.array([[p.x_m, p.y_m] for p in route.points], dtype=float)
        self.limit = np.array([p.speed_limit_mps for p in route.points], dtype=float)
        self.left = np.array([p.left_bound_m for p in route.points], dtype=float)
        self.right = np.array([p.right_bound_m for p in route.points], dtype=float)
        self.lane_w = route.lane_width_m
        self.offset_m = 0.0
        self._avoid: int | None = None
        seg = np.diff(self.xy, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        self._i = 0

    def _nearest(self, x: float, y: float) -> int:
        lo, hi = max(0, self._i - 5), min(len(self.xy), self._i + 60)
        d = np.hypot(self.xy[lo:hi, 0] - x, self.xy[lo:hi, 1] - y)
        self._i = lo + int(np.argmin(d))
        return self._i

    def act(self, ego: EgoState, objects: ObjectList | None) -> tuple[float, float]:
        """(speed_mps, steer_rad) for this tick."""
        c = self.cfg
        i = self._nearest(ego.x_m, ego.y_m)
        look = max(c.lookahead_min_m, c.lookahead_s * ego.speed_mps)
        j = int(np.searchsorted(self.s, self.s[i] + look))
        j = min(j, len(self.xy) - 1)
        tx, ty = self.xy[j]
        self._update_offset(ego, objects, i)
        if self.offset_m:
            k = min(j + 1, len(self.xy) - 1)
            hx, hy = self.xy[k] - self.xy[max(k - 1, 0)]
            n = math.hypot(hx, hy) or 1.0
            tx, ty = tx - hy / n * self.offset_m, ty + hx / n * self.offset_m
        alpha = math.atan2(ty - ego.y_m, tx - ego.x_m) - ego.yaw_rad
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        dist = max(math.hypot(tx - ego.x_m, ty - ego.y_m), 1e-3)
        steer = math.atan2(2.0 * ego.wheelbase_m * math.sin(alpha), dist)
        steer = max(-c.max_steer_rad, min(c.max_steer_rad, steer))
        v = c.speed_scale * float(self.limit[i])
        gap, lead_v = self._lead(ego, objects)
        if gap is not None:
            safe = max(0.0, gap - c.standstill_m)
            v_brake = math.sqrt(2.0 * c.decel_mps2 * safe)
            v_follow = lead_v + (gap - c.standstill_m - c.time_gap_s * ego.speed_mps) / 2.0
            v = max(0.0, min(v, v_brake, max(v_follow, 0.0) if gap < 25.0 else v))
        return v, steer

    def _update_offset(self, ego: EgoState, objects: ObjectList | None, i: int) -> None:
        if self._avoid is not None:
            o = next((o for o in (objects.objects if objects else []) if o.id == self._avoid), None)
            x = self._ego_xy(ego, o.x_m, o.y_m)[0] if o is not None else -99.0
            if o is None or x < -(0.5 * (ego.length_m + o.length_m) + 3.0):
                self._avoid, self.offset_m = None, 0.0
            return
        found = self._in_path(ego, objects)
        if found is None:
            return
        gap, _, oid = found
        o = next(o for o in objects.objects if o.id == oid)  # type: ignore[union-attr]
        standing = math.hypot(o.vx_mps, o.vy_mps) < 0.3 and o.cls != ObjectClass.PEDESTRIAN
        if gap < self.cfg.avoid_gap_m and standing:
            if self.left[i] > 1.5 * self.lane_w:
                self._avoid, self.offset_m = oid, self.lane_w
            elif self.right[i] > 1.5 * self.lane_w:
                self._avoid, self.offset_m = oid, -self.lane_w

    @staticmethod
    def _ego_xy(ego: EgoState, x: float, y: float) -> tuple[float, float]:
        cy, sy = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
        dx, dy = x - ego.x_m, y - ego.y_m
        return cy * dx + sy * dy, -sy * dx + cy * dy

    def _in_path(
        self, ego: EgoState, objects: ObjectList | None, horizons_s: tuple[float, ...] = (0.0,)
    ) -> tuple[float, float, int] | None:
        """Nearest object in the ego's path now, or (with horizons) at constant velocity
        within those times: (gap_m, speed along the ego heading, id)."""
        if objects is None:
            return None
        cy, sy = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
        best: tuple[float, float, int] | None = None
        for o in objects.objects:
            x, y = self._ego_xy(ego, o.x_m, o.y_m)
            vx, vy = cy * o.vx_mps + sy * o.vy_mps, -sy * o.vx_mps + cy * o.vy_mps
            half = 0.5 * (ego.width_m + o.width_m) + 0.3
            hit = any(x + vx * t > 0 and abs(y + vy * t) <= half for t in horizons_s)
            if not hit:
                continue
            gap = x - 0.5 * (ego.length_m + o.length_m)
            if best is None or gap < best[0]:
                best = (gap, vx, o.id)
        return best

    def _lead(self, ego: EgoState, objects: ObjectList | None) -> tuple[float | None, float]:
        found = self._in_path(ego, objects, (0.0, 0.75, 1.5, 2.25))
        if found is None or (self._avoid is not None and found[2] == self._avoid):
            return None, 0.0
        return found[0], found[1]
