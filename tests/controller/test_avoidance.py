"""Obstacle avoidance: canned crossings and cut-ins stay collision-free (real solves).

The loop integrates the ego with the bicycle model and moves objects at constant velocity,
exactly the prediction model, so a collision here is a controller failure.
"""

from __future__ import annotations

import pytest

from services.controller.smpc import SemanticMPC
from shared.messages import ObjectClass, Strategy
from tests.controller.canned import LANE_W, ego_at, obj, rollout, straight_route

PED, BIKE, CAR = ObjectClass.PEDESTRIAN, ObjectClass.TWO_WHEELER, ObjectClass.CAR

SCENES = {
    "pedestrian_crossing_from_right": [obj(1, 20.0, -4.0, vy_mps=1.2, cls=PED)],
    "jaywalker_running_from_left": [obj(1, 15.0, 6.0, vy_mps=-1.8, cls=PED)],
    "two_wheeler_cut_in": [obj(1, 8.0, LANE_W, vx_mps=5.0, vy_mps=-0.9, cls=BIKE)],
    "car_cut_in_close_ahead": [obj(1, 6.0, LANE_W, vx_mps=4.0, vy_mps=-1.2, cls=CAR)],
    "oncoming_car_and_crossing_pedestrian": [
        obj(1, 40.0, LANE_W, vx_mps=-5.0, cls=CAR),
        obj(2, 18.0, -3.0, vy_mps=1.0, cls=PED),
    ],
    "crowd_of_eight": [
        obj(1, 14.0, -3.5, vy_mps=1.1, cls=PED),
        obj(2, 24.0, 5.0, vy_mps=-1.0, cls=PED),
        obj(3, 10.0, LANE_W, vx_mps=4.5, vy_mps=-0.7, cls=BIKE),
        obj(4, 45.0, LANE_W, vx_mps=-4.0, cls=CAR),
        obj(5, 30.0, -3.0, cls=CAR),
        obj(6, 36.0, -3.0, cls=CAR),
        obj(7, 60.0, 0.0, vx_mps=2.0, cls=CAR),
        obj(8, 5.0, -6.0, vx_mps=1.0, cls=PED),
    ],
}


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_nominal_mpc_is_collision_free(mpc: SemanticMPC, scene: str):
    r = rollout(mpc, ego_at(speed_mps=5.0), SCENES[scene], straight_route(), None, 120)
    assert not r.collided(), f"collision in {scene}"
    assert r.xy[-1, 0] > 5.0  # it still makes progress
    emergency = sum(c.fallback == "emergency_stop" for c in r.commands)
    assert emergency == 0


@pytest.mark.parametrize("strategy", [Strategy.OVERTAKE, Strategy.NUDGE, Strategy.CRUISE])
def test_strategies_avoid_a_cut_in(mpc: SemanticMPC, strategy: Strategy):
    scene = SCENES["two_wheeler_cut_in"] + [obj(9, 30.0, 0.0, vx_mps=2.0, cls=CAR)]
    r = rollout(mpc, ego_at(speed_mps=5.0), scene, straight_route(), strategy, 120)
    assert not r.collided()
