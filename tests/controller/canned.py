"""Canned situations for controller tests: a straight two-lane road and a closed loop.

The loop integrates the ego with the same bicycle model and moves objects at constant
velocity; it does not use the world service.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.controller.smpc import SemanticMPC, simulate_step
from shared.messages import (
    ControlCommand,
    EgoState,
    ObjectClass,
    ObjectList,
    Route,
    RoutePoint,
    Strategy,
    TrackedObject,
)

LANE_W = 3.5
DT = 0.05


def straight_route(
    length_m: float = 200.0,
    left_m: float = 1.5 * LANE_W,
    right_m: float = 0.5 * LANE_W,
    speed_mps: float = 6.0,
) -> Route:
    """Ego lane centred on y = 0 along +x; by default an adjacent lane on the left."""
    xs = np.arange(0.0, length_m + 1e-9, 5.0)
    pts = [
        RoutePoint(
            x_m=float(x),
            y_m=0.0,
            left_bound_m=left_m,
            right_bound_m=right_m,
            speed_limit_mps=speed_mps,
        )
        for x in xs
    ]
    return Route(sim_time_s=0.0, route_id="straight", lane_width_m=LANE_W, points=pts)


def ego_at(
    x_m: float = 0.0,
    y_m: float = 0.0,
    speed_mps: float = 5.0,
    yaw_rad: float = 0.0,
    t_s: float = 0.0,
    tick: int = 0,
) -> EgoState:
    return EgoState(
        sim_time_s=t_s, tick=tick, x_m=x_m, y_m=y_m, yaw_rad=yaw_rad, speed_mps=speed_mps
    )


def obj(
    oid: int,
    x_m: float,
    y_m: float,
    vx_mps: float = 0.0,
    vy_mps: float = 0.0,
    cls: ObjectClass = ObjectClass.CAR,
    length_m: float | None = None,
    width_m: float | None = None,
) -> TrackedObject:
    size = {
        ObjectClass.CAR: (4.0, 1.8),
        ObjectClass.TWO_WHEELER: (1.8, 0.7),
        ObjectClass.PEDESTRIAN: (0.5, 0.5),
        ObjectClass.UNKNOWN: (1.0, 1.0),
    }[cls]
    moving = math.hypot(vx_mps, vy_mps) > 1e-6
    yaw = math.atan2(vy_mps, vx_mps) if moving else 0.0
    return TrackedObject(
        id=oid,
        cls=cls,
        x_m=x_m,
        y_m=y_m,
        yaw_rad=yaw,
        vx_mps=vx_mps,
        vy_mps=vy_mps,
        length_m=length_m or size[0],
        width_m=width_m or size[1],
        confidence=1.0,
    )


def move(o: TrackedObject, dt_s: float) -> TrackedObject:
    return o.model_copy(update={"x_m": o.x_m + o.vx_mps * dt_s, "y_m": o.y_m + o.vy_mps * dt_s})


def overlap(ego: EgoState, o: TrackedObject) -> bool:
    """Separating-axis test of the two footprints (rectangles)."""

    def corners(x, y, yaw, length, width):
        c, s = math.cos(yaw), math.sin(yaw)
        pts = []
        for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            lx, ly = a * length / 2, b * width / 2
            pts.append((x + c * lx - s * ly, y + s * lx + c * ly))
        return np.array(pts)

    A = corners(ego.x_m, ego.y_m, ego.yaw_rad, ego.length_m, ego.width_m)
    B = corners(o.x_m, o.y_m, o.yaw_rad, o.length_m, o.width_m)
    for poly in (A, B):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            pa, pb = A @ n, B @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


@dataclass
class Rollout:
    egos: list[EgoState] = field(default_factory=list)
    commands: list[ControlCommand] = field(default_factory=list)
    objects: list[list[TrackedObject]] = field(default_factory=list)

    @property
    def xy(self) -> np.ndarray:
        return np.array([[e.x_m, e.y_m] for e in self.egos])

    @property
    def speeds(self) -> np.ndarray:
        return np.array([e.speed_mps for e in self.egos])

    def collided(self) -> bool:
        return any(
            overlap(e, o) for e, objs in zip(self.egos, self.objects, strict=True) for o in objs
        )

    def min_gap_to(self, oid: int) -> float:
        """Smallest centre distance to object ``oid`` over the rollout."""
        out = math.inf
        for e, objs in zip(self.egos, self.objects, strict=True):
            for o in objs:
                if o.id == oid:
                    out = min(out, math.hypot(o.x_m - e.x_m, o.y_m - e.y_m))
        return out


def rollout(
    mpc: SemanticMPC,
    ego: EgoState,
    objects: list[TrackedObject],
    route: Route,
    strategy: Strategy | None,
    ticks: int,
) -> Rollout:
    mpc.reset()
    out = Rollout()
    for k in range(ticks):
        ego = ego.model_copy(update={"tick": k, "sim_time_s": k * DT})
        out.egos.append(ego)
        out.objects.append(list(objects))
        cmd = mpc.make_step(
            ego, ObjectList(sim_time_s=ego.sim_time_s, tick=k, objects=objects), route, strategy
        )
        out.commands.append(cmd)
        ego = simulate_step(ego, cmd, DT, k + 1)
        objects = [move(o, DT) for o in objects]
    return out
