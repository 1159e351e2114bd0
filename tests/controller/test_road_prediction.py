"""Obstacle predictions along the road (``prediction = "road"``, opt-in).

The paper's constant-velocity prediction is a straight line in the plane. On a tight bend an
oncoming car's line cuts into the robot's lane within the horizon, the hard ellipse bound
sweeps over where the robot stops, and the robot was pushed across the road (found with a
scenario of one's own, docs/controller.md). In route coordinates the car keeps its lane.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.controller.config import config_digest, load_config
from services.controller.prediction import predict_obstacles, route_tracks
from services.controller.route import RouteGeometry
from services.world.scenarios import parse_scenario
from services.world.sim import World
from shared.messages import ObjectClass, Route, RoutePoint
from tests.controller.canned import LANE_W, ego_at, obj

#: the scenario that showed it (docs/controller.md, "Known failures")
SCENARIO = """
name = "s4-bend-obstacle"
[map]
kind = "urban"
lanes_forward = 1
lanes_backward = 1
bend_deg = 40
length_m = 150
[ego]
start_s_m = 10
route_length_m = 110
[[agents]]
name = "debris"
cls = "unknown"
lane = 0
s_m = 70
behaviour = { kind = "static", trigger = { kind = "distance", distance_m = 25 } }
[[agents]]
name = "oncoming"
cls = "car"
lane = 1
s_m = 130
speed_mps = 3.5
behaviour = { kind = "idm", idm = { desired_speed_mps = 3.5 } }
"""


def arc_route(radius_m: float = 30.0, length_m: float = 80.0) -> Route:
    """A left bend of constant radius, centred on (0, radius): the lane starts along +x."""
    pts = []
    for s in np.arange(0.0, length_m + 1e-9, 1.0):
        a = s / radius_m
        pts.append(
            RoutePoint(
                x_m=float(radius_m * math.sin(a)),
                y_m=float(radius_m * (1.0 - math.cos(a))),
                left_bound_m=1.5 * LANE_W,
                right_bound_m=0.5 * LANE_W,
                speed_limit_mps=5.0,
            )
        )
    return Route(sim_time_s=0.0, route_id="arc", lane_width_m=LANE_W, points=pts)


def _oncoming(geom: RouteGeometry, s_m: float, speed_mps: float):
    """A car in the adjacent (left) lane at arc length ``s_m``, driving against the route."""
    centre, normal = geom.centre_normal(np.array([s_m]))
    x, y = centre[0] + LANE_W * normal[0]
    tan = geom.tangent(np.array([s_m]))[0]
    return obj(2, float(x), float(y), vx_mps=-speed_mps * tan[0], vy_mps=-speed_mps * tan[1],
               cls=ObjectClass.CAR)  # fmt: skip


def test_an_oncoming_car_on_a_bend_keeps_its_lane_along_the_road() -> None:
    geom = RouteGeometry(arc_route())
    car = _oncoming(geom, 40.5, 3.5)  # (mid-segment: at a vertex its tangent is either side's)
    ego = ego_at(speed_mps=2.0)
    tracks = route_tracks(geom, [car])
    straight = predict_obstacles(ego, [car], 1, 18, 0.3)
    road = predict_obstacles(ego, [car], 1, 18, 0.3, road=(geom, tracks))
    assert np.array_equal(straight[0], road[0])  # now: the same row
    s, lat = geom.project_many(road[:, 0, 0:2])
    assert np.allclose(lat, LANE_W, atol=0.05)  # in its lane at every stage
    # at its speed along the road (one stage's projection jumps at a vertex of the polyline)
    assert np.all(np.diff(s) < 0) and abs((s[-1] - s[0]) - (-3.5 * 18 * 0.3)) < 0.05
    _, lat_straight = geom.project_many(straight[:, 0, 0:2])
    assert lat_straight[-1] < LANE_W - 2.0  # the straight line has left its lane by then
    # its heading turns with the road: against the tangent where it is predicted
    yaw = np.arctan2(road[:, 0, 3], road[:, 0, 2])
    tan = geom.tangent(s)
    against = np.arctan2(-tan[:, 1], -tan[:, 0])
    assert np.allclose(np.angle(np.exp(1j * (yaw - against))), 0.0, atol=0.05)


def test_far_from_the_route_an_object_keeps_the_straight_line() -> None:
    geom = RouteGeometry(arc_route())
    walker = obj(3, 20.0, -15.0, vx_mps=1.0, cls=ObjectClass.PEDESTRIAN)  # 15 m off
    ego = ego_at()
    tracks = route_tracks(geom, [walker])
    straight = predict_obstacles(ego, [walker], 2, 18, 0.3)
    assert np.array_equal(
        straight, predict_obstacles(ego, [walker], 2, 18, 0.3, road=(geom, tracks))
    )


def test_the_option_is_in_the_digest_only_when_set() -> None:
    shipped = load_config()
    assert shipped.prediction == "straight"  # the default: the paper's prediction
    road = shipped.model_copy(update={"prediction": "road"})
    assert config_digest(road) != config_digest(shipped)
    # (the shipped digest is the one every dataset card and stored result records)
    assert config_digest(shipped) == "8edb9642f96847a0"


def test_on_the_bend_with_an_oncoming_car_the_robot_stops_aligned() -> None:
    """The scenario that showed it (docs/controller.md), nominal strategy (RDA), in process:
    with road predictions the robot stops behind the obstacle along the road."""
    from services.controller.smpc import SemanticMPC

    world = World.from_scenario(parse_scenario(SCENARIO, Path("s4-bend-obstacle.toml")), 0)
    mpc = SemanticMPC(load_config().model_copy(update={"prediction": "road"}))
    route = world.route()
    geom = RouteGeometry(route)
    worst = 0.0
    for _ in range(int(22.0 / world.dt_s)):
        ego = world.ego_state()
        cmd = mpc.make_step(ego, world.perceive(), route)
        world.step(cmd.speed_mps, cmd.steer_rad)
        s, _ = geom.project(ego.x_m, ego.y_m)
        road_heading = geom.heading_rad(s)
        worst = max(worst, abs(math.remainder(ego.yaw_rad - road_heading, math.tau)))
        if world.done:
            break
    assert not world.collisions
    assert worst < 0.35  # (the straight prediction turned it 1.35 rad off the road)
