"""A minimal route follower (pure pursuit at a fixed speed) for benchmarks, tests and dataset
rollouts that need *some* closed-loop driver without the MPC. It ignores agents on purpose."""

from __future__ import annotations

import math

import numpy as np

from services.world.geometry import wrap_angle
from shared.messages import EgoState, ObjectList, Route


class PurePursuit:
    """Track ``route`` at ``speed_mps`` with a pure-pursuit steering law (lookahead ~2.5 m)."""

    def __init__(self, route: Route, speed_mps: float = 3.5, lookahead_m: float = 2.5) -> None:
        self.xy = np.array([[p.x_m, p.y_m] for p in route.points])
        self.speed_mps = speed_mps
        self.lookahead_m = lookahead_m
        self._k = 0

    def command(self, ego: EgoState) -> tuple[float, float]:
        """(speed_mps, steer_rad) for the current ego state."""
        lo, hi = max(0, self._k - 5), min(len(self.xy), self._k + 40)
        d = np.hypot(self.xy[lo:hi, 0] - ego.x_m, self.xy[lo:hi, 1] - ego.y_m)
        self._k = lo + int(np.argmin(d))
        j = self._k
        while (
            j < len(self.xy) - 1
            and math.hypot(self.xy[j, 0] - ego.x_m, self.xy[j, 1] - ego.y_m) < self.lookahead_m
        ):
            j += 1
        tx, ty = self.xy[j]
        alpha = math.atan2(ty - ego.y_m, tx - ego.x_m) - ego.yaw_rad
        alpha = wrap_angle(alpha)
        ld = max(math.hypot(tx - ego.x_m, ty - ego.y_m), 0.5)
        steer = math.atan(2.0 * ego.wheelbase_m * math.sin(alpha) / ld)
        return self.speed_mps, steer


class CautiousPursuit(PurePursuit):
    """Pure pursuit whose speed is capped so it can stop before anything perceived in its
    corridor (now or 1.5 s ahead at constant velocity). It never changes lanes, so a blocked
    lane means a stop: a simple, honest baseline driver, not a planner."""

    def __init__(
        self,
        route: Route,
        speed_mps: float = 3.8,
        lookahead_m: float = 2.5,
        brake_mps2: float = 3.0,
        margin_m: float = 2.0,
    ) -> None:
        super().__init__(route, speed_mps, lookahead_m)
        self.brake_mps2 = brake_mps2
        self.margin_m = margin_m

    def command_with_objects(self, ego: EgoState, objects: ObjectList) -> tuple[float, float]:
        speed, steer = self.command(ego)
        c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
        best = math.inf
        for o in objects.objects:
            for t in (0.0, 0.75, 1.5):
                dx = o.x_m + o.vx_mps * t - ego.x_m
                dy = o.y_m + o.vy_mps * t - ego.y_m
                lon, lat = dx * c + dy * s, -dx * s + dy * c
                rel = o.yaw_rad - ego.yaw_rad
                half_lat = abs(math.sin(rel)) * o.length_m / 2 + abs(math.cos(rel)) * o.width_m / 2
                half_lon = abs(math.cos(rel)) * o.length_m / 2 + abs(math.sin(rel)) * o.width_m / 2
                if lon > 0 and abs(lat) < ego.width_m / 2 + half_lat + 0.4:
                    best = min(best, lon - ego.length_m / 2 - half_lon)
        if math.isfinite(best):
            room = max(best - self.margin_m, 0.0)
            speed = min(speed, math.sqrt(2 * self.brake_mps2 * room))
        return speed, steer
