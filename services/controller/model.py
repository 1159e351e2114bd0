"""Kinematic bicycle model: state [x, y, yaw], input [v, delta] (paper eq. 1).

The same discretisation is offered twice: as a CasADi function for the optimal-control
problem and as plain numpy for closed-loop rollouts, so the plan and the simulation agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import casadi as ca

NX = 3  # x_m, y_m, yaw_rad
NU = 2  # speed_mps, steer_rad


@dataclass(frozen=True)
class BicycleModel:
    """Rear-axle kinematic bicycle integrated with one RK2 (midpoint) step of ``dt_s``."""

    wheelbase_m: float = 1.0

    def rate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array(
            [
                u[0] * math.cos(x[2]),
                u[0] * math.sin(x[2]),
                u[0] / self.wheelbase_m * math.tan(u[1]),
            ]
        )

    def step(self, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance the state by ``dt_s`` under constant input ``u`` (numpy)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        mid = x + 0.5 * dt_s * self.rate(x, u)
        return x + dt_s * self.rate(mid, u)

    def casadi_step(self, dt_s: float) -> ca.Function:
        """CasADi ``F(x, u, wheelbase) -> x_next`` with the same midpoint rule."""
        import casadi as ca

        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        wb = ca.SX.sym("wheelbase")

        def f(s):
            return ca.vertcat(u[0] * ca.cos(s[2]), u[0] * ca.sin(s[2]), u[0] / wb * ca.tan(u[1]))

        mid = x + 0.5 * dt_s * f(x)
        return ca.Function("F", [x, u, wb], [x + dt_s * f(mid)], ["x", "u", "wb"], ["x_next"])
