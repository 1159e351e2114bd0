"""A minimal route follower (pure pursuit at a fixed speed) for benchmarks, tests and dataset
rollouts that need *some* closed-loop driver without the MPC. It ignores agents on purpose."""

from __future__ import annotations

import math

import numpy as np

from shared.messages import EgoState, Route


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
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        ld = max(math.hypot(tx - ego.x_m, ty - ego.y_m), 0.5)
        steer = math.atan(2.0 * ego.wheelbase_m * math.sin(alpha) / ld)
        return self.speed_mps, steer
