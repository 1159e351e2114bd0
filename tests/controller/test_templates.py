"""Each strategy template produces its behaviour in a canned situation (real solves)."""

from __future__ import annotations

import numpy as np
import pytest

from services.controller.config import load_config
from services.controller.reference import STOP_DEADBAND_M
from services.controller.smpc import SemanticMPC
from shared.messages import ObjectClass, ObjectList, Strategy
from tests.controller.canned import LANE_W, ego_at, obj, rollout, straight_route

EGO_HL, EGO_HW = 0.8, 0.45


@pytest.mark.parametrize("strategy", [None, *Strategy])
def test_every_template_solves_on_a_free_road(mpc: SemanticMPC, strategy: Strategy | None):
    r = rollout(mpc, ego_at(speed_mps=3.0), [], straight_route(), strategy, 40)
    assert all(c.solver_status == "ok" and c.fallback is None for c in r.commands)
    assert all(c.active_strategy == strategy for c in r.commands)
    assert r.xy[-1, 0] > r.xy[0, 0]


def test_cruise_reaches_nominal_speed_and_follow_is_slower(mpc: SemanticMPC):
    route = straight_route(speed_mps=6.0)
    cruise = rollout(mpc, ego_at(speed_mps=2.0), [], route, Strategy.CRUISE, 120)
    follow = rollout(mpc, ego_at(speed_mps=2.0), [], route, Strategy.FOLLOW, 120)
    assert cruise.speeds[-1] == pytest.approx(6.0, abs=0.2)
    scale = load_config().strategies[Strategy.FOLLOW].path.speed_scale
    assert follow.speeds[-1] == pytest.approx(6.0 * scale, abs=0.2)


def test_follow_and_yield_keep_larger_gaps_than_cruise(mpc: SemanticMPC):
    route = straight_route()
    lead = [obj(1, 18.0, 0.0, vx_mps=2.5)]
    gaps = {
        s: rollout(mpc, ego_at(speed_mps=4.0), lead, route, s, 240).min_gap_to(1)
        for s in (Strategy.CRUISE, Strategy.FOLLOW, Strategy.YIELD)
    }
    assert gaps[Strategy.FOLLOW] > gaps[Strategy.CRUISE] + 2.0
    assert gaps[Strategy.YIELD] > gaps[Strategy.FOLLOW] + 1.0


def test_yield_decelerates_for_a_pedestrian_entering_the_path(mpc: SemanticMPC):
    route = straight_route()
    ped = [obj(1, 22.0, -4.0, vy_mps=0.8, cls=ObjectClass.PEDESTRIAN)]
    cruise = rollout(mpc, ego_at(speed_mps=5.0), ped, route, Strategy.CRUISE, 100)
    yld = rollout(mpc, ego_at(speed_mps=5.0), ped, route, Strategy.YIELD, 100)
    assert not yld.collided() and not cruise.collided()
    assert yld.speeds[:60].min() < 2.5
    assert yld.min_gap_to(1) > cruise.min_gap_to(1)


def test_stop_halts_before_the_stop_point(mpc: SemanticMPC):
    route = straight_route()
    x_ped = 25.0
    r = rollout(
        mpc,
        ego_at(speed_mps=5.0),
        [obj(1, x_ped, 0.3, cls=ObjectClass.PEDESTRIAN)],
        route,
        Strategy.STOP,
        200,
    )
    standoff = load_config().strategies[Strategy.STOP].path.stop_standoff_m
    stop_point = x_ped - 0.25 - EGO_HL - standoff  # ego centre at the stop point
    assert r.speeds[-1] < 0.05
    assert r.xy[:, 0].max() <= stop_point + 0.05  # never past the stop point
    assert r.xy[-1, 0] >= stop_point - STOP_DEADBAND_M - 0.05  # and not far short of it
    assert abs(r.xy[:, 1]).max() < 0.05
    assert not r.collided()


def test_stop_without_conflict_brakes_comfortably_to_a_halt(mpc: SemanticMPC):
    r = rollout(mpc, ego_at(speed_mps=5.0), [], straight_route(), Strategy.STOP, 120)
    assert r.speeds[-1] < 0.05
    assert np.diff(r.speeds).min() >= -4.0 * 0.05 - 1e-6  # within the decel limit


def test_nudge_offsets_laterally_within_the_lane_and_passes(mpc: SemanticMPC):
    route = straight_route()
    box = obj(1, 25.0, 1.1, cls=ObjectClass.UNKNOWN, length_m=1.0, width_m=1.0)
    r = rollout(mpc, ego_at(speed_mps=4.0), [box], route, Strategy.NUDGE, 220)
    near = np.abs(r.xy[:, 0] - 25.0) < 2.0
    assert near.any(), "the ego must reach and pass the obstacle"
    assert r.xy[near, 1].max() < -0.5  # shifted away (obstacle is on the left)
    assert r.xy[:, 1].min() > -(0.5 * LANE_W - EGO_HW) - 0.05  # stays in its lane
    assert r.xy[-1, 0] > 30.0
    assert not r.collided()
    assert r.speeds[-1] == pytest.approx(6.0 * 0.6, abs=0.1)  # reduced speed


def test_nudge_from_a_standstill_close_behind_an_obstacle_still_passes(mpc: SemanticMPC):
    """The situation of a late decision: the ego already stopped ~3.5 m behind a static box
    that covers the right half of its lane. The in-lane shift must be complete at the box (a
    ramp of fixed length anchored at the ego recedes as it creeps closer, and the gap rule
    then parks it behind the box for good).

    So close, the ego passes turned, and the obstacle ellipse holds for its turned box
    (prediction.predict_obstacles): its centre swings about 0.6 m into the free lane on the
    left (the ellipse before 2026-12-22, which took the ego aligned, kept it in its lane)."""
    route = straight_route()
    box = obj(1, 6.0, -0.4, cls=ObjectClass.UNKNOWN, length_m=1.1, width_m=1.1)
    r = rollout(mpc, ego_at(x_m=1.2, speed_mps=0.0), [box], route, Strategy.NUDGE, 240)
    assert r.xy[-1, 0] > 10.0, "the ego must get past the box"
    assert not r.collided()
    assert r.xy[:, 1].max() < 0.5 * LANE_W + 1.0  # its centre stays in the left lane's half
    assert abs(r.xy[-1, 1]) < 0.05  # and it returns to its lane


def test_overtake_changes_lane_and_returns_after_passing(mpc: SemanticMPC):
    route = straight_route(length_m=250.0)
    lead = [obj(1, 15.0, 0.0, vx_mps=1.5)]
    r = rollout(mpc, ego_at(speed_mps=4.0), lead, route, Strategy.OVERTAKE, 400)
    assert not r.collided()
    lead_x = 15.0 + 1.5 * 0.05 * np.arange(len(r.egos))
    beside = np.abs(r.xy[:, 0] - lead_x) < 2.0
    assert beside.any(), "the ego must pass the lead"
    assert r.xy[beside, 1].min() > 0.8 * LANE_W  # in the adjacent lane while beside it
    assert r.xy[-1, 0] > lead_x[-1] + 10.0
    assert abs(r.xy[-1, 1]) < 0.3  # back in its lane
    assert all(c.fallback is None for c in r.commands)


def test_a_late_overtake_close_behind_a_slow_platoon_changes_lane_without_swerving(
    mpc: SemanticMPC,
):
    """The keyframe situation of slow traffic: the decision comes when the platoon is already
    close, so the lane-change ramp began behind the ego. The reference must join it from
    where the ego is; a reference that jumps sideways made the tracking cost swerve (yaw
    ~0.8 rad), overshoot the target lane off the road and cut back into the platoon."""
    route = straight_route(length_m=250.0)
    platoon = [obj(i + 1, 9.0 + 7.0 * i, 0.0, vx_mps=0.6) for i in range(4)]
    r = rollout(mpc, ego_at(speed_mps=3.5), platoon, route, Strategy.OVERTAKE, 240)
    assert not r.collided()
    yaw = np.array([e.yaw_rad for e in r.egos])
    assert np.abs(yaw).max() < 0.55, "the lane change must not swerve"
    assert r.xy[:, 1].max() < 1.5 * LANE_W - EGO_HW, "it must stay on the road"
    assert r.xy[:, 1].max() > 0.8 * LANE_W, "it must change lane"
    assert r.xy[-1, 0] > 9.0 + 21.0 + 0.6 * 0.05 * 240, "it must pass the whole platoon"


@pytest.mark.parametrize("gap_m", [4.0, 5.0, 6.0])
def test_overtake_from_a_standstill_behind_a_static_obstacle_passes(mpc: SemanticMPC, gap_m):
    """After a stop (standoff 4 m) the refreshed decision says overtake: the lane change must
    start from the standstill, not creep up and park because its join never clears the box."""
    route = straight_route(length_m=250.0)
    box = obj(1, gap_m, 0.0, cls=ObjectClass.UNKNOWN, length_m=1.4, width_m=1.4)
    r = rollout(mpc, ego_at(speed_mps=0.0), [box], route, Strategy.OVERTAKE, 300)
    assert not r.collided()
    assert r.xy[-1, 0] > gap_m + 10.0, "the ego must get past the box"


def test_a_reference_starts_where_the_ego_is(mpc: SemanticMPC):
    """Back to the centreline after a nudge: no lateral jump at the ego, a gradual return."""
    route = straight_route()
    mpc.make_step(ego_at(y_m=1.0, speed_mps=3.0), ObjectList(sim_time_s=0.0, tick=0), route, None)
    ref = mpc.last_reference
    assert ref is not None
    assert ref.offset_m[0] == pytest.approx(1.0, abs=1e-6)
    assert np.all(np.diff(ref.offset_m) <= 1e-9) and ref.offset_m[-1] < 0.05
    assert np.abs(np.diff(ref.offset_m) / np.maximum(np.diff(ref.s_m), 1e-6)).max() < 0.45


def test_overtake_passes_on_the_right_when_a_stopped_car_blocks_the_left_lane(
    mpc: SemanticMPC,
):
    """Experiment 3's deadlock: cargo in the ego lane, and the lead that braked to a stop in
    the left lane right beside it. A left-only overtake waits behind them for good; with the
    right lane free the pass goes right, and returns."""
    route = straight_route(length_m=250.0, right_m=1.5 * LANE_W)
    cargo = obj(1, 20.0, 0.2, cls=ObjectClass.UNKNOWN, length_m=1.4, width_m=1.4)
    stopped = obj(2, 17.0, LANE_W, length_m=4.3, width_m=1.8)
    r = rollout(mpc, ego_at(speed_mps=4.0), [cargo, stopped], route, Strategy.OVERTAKE, 300)
    assert not r.collided()
    beside = np.abs(r.xy[:, 0] - 20.0) < 1.0
    assert beside.any(), "the ego must pass the cargo"
    assert r.xy[beside, 1].max() < -0.7 * LANE_W  # in the right lane while beside it
    assert r.xy[:, 1].min() > -1.5 * LANE_W + EGO_HW  # on the road
    assert abs(r.xy[-1, 1]) < 0.3  # back in its lane


def test_overtake_takes_the_free_side_even_from_left_of_the_lane_centre(mpc: SemanticMPC):
    """highway-brake seed 1001: a nudge away from the cargo had left the ego 0.4 m left of
    its lane centre (more than a tenth of a lane) when the lead braked to a stop in the left
    lane beside the cargo. Holding the side it leant to, the overtake waited there for good;
    the free right lane is the one to pass in."""
    route = straight_route(length_m=250.0, right_m=1.5 * LANE_W)
    cargo = obj(1, 20.0, -0.3, cls=ObjectClass.UNKNOWN, length_m=1.4, width_m=1.4)
    stopped = obj(2, 22.0, LANE_W, length_m=4.3, width_m=1.8)
    start = ego_at(y_m=0.2 * LANE_W, speed_mps=3.0)
    r = rollout(mpc, start, [cargo, stopped], route, Strategy.OVERTAKE, 300)
    assert not r.collided()
    beside = np.abs(r.xy[:, 0] - 20.0) < 1.0
    assert beside.any(), "the ego must pass the cargo"
    assert r.xy[beside, 1].max() < -0.7 * LANE_W  # in the right lane while beside it


def test_overtake_keeps_left_when_the_left_lane_is_free(mpc: SemanticMPC):
    route = straight_route(length_m=250.0, right_m=1.5 * LANE_W)
    cargo = obj(1, 20.0, 0.2, cls=ObjectClass.UNKNOWN, length_m=1.4, width_m=1.4)
    r = rollout(mpc, ego_at(speed_mps=4.0), [cargo], route, Strategy.OVERTAKE, 200)
    assert not r.collided()
    beside = np.abs(r.xy[:, 0] - 20.0) < 1.0
    assert beside.any() and r.xy[beside, 1].min() > 0.7 * LANE_W


def test_overtake_from_the_leftmost_lane_passes_on_the_right(mpc: SemanticMPC):
    """keyframes seed 5015: the ego in the leftmost of two lanes, a cargo ahead in it. Left
    of the lane there is only its edge: an overtake that squeezes left stops at the edge for
    good. The lane on the right is the one to pass in."""
    route = straight_route(length_m=250.0, left_m=0.5 * LANE_W + 0.3, right_m=1.5 * LANE_W)
    cargo = obj(1, 20.0, 0.1, cls=ObjectClass.UNKNOWN, length_m=1.0, width_m=0.7)
    r = rollout(mpc, ego_at(speed_mps=4.0), [cargo], route, Strategy.OVERTAKE, 300)
    assert not r.collided()
    beside = np.abs(r.xy[:, 0] - 20.0) < 1.0
    assert beside.any(), "the ego must pass the cargo"
    assert r.xy[beside, 1].max() < -0.7 * LANE_W  # in the right lane while beside it
    assert abs(r.xy[-1, 1]) < 0.3  # back in its lane


def _overtake_without_an_adjacent_lane(mpc: SemanticMPC):
    route = straight_route(left_m=0.5 * LANE_W + 0.3)
    lead = [obj(1, 15.0, 0.0, vx_mps=1.5)]
    return rollout(mpc, ego_at(speed_mps=4.0), lead, route, Strategy.OVERTAKE, 200)


def test_overtake_without_an_adjacent_lane_keeps_its_lane(mpc: SemanticMPC):
    r = _overtake_without_an_adjacent_lane(mpc)
    assert not r.collided()
    assert mpc.last_reference is not None and mpc.last_reference.lane_change_allowed is False
    assert r.xy[:, 1].max() < 0.5 * LANE_W + 0.3  # its centre stays on the road


def test_overtake_without_an_adjacent_lane_stays_in_the_corridor(mpc: SemanticMPC):
    r = _overtake_without_an_adjacent_lane(mpc)
    assert r.xy[:, 1].max() < 0.5 * LANE_W + 0.3 - EGO_HW - 0.1 + 0.011  # bound + margin


@pytest.mark.parametrize(
    ("speed", "yaw_out", "steer_out"),
    [
        (0.0, 0.0, 0.0),
        (0.0, 0.1, 0.1),
        (3.0, 0.0, 0.0),
        (3.0, 0.1, 0.0),
        (3.0, 0.1, 0.1),
        (6.0, 0.05, 0.1),
    ],
)
@pytest.mark.parametrize("y_m", [1.55, 1.65, -0.10, -0.20])
def test_a_corridor_widened_for_the_ego_holds_it_then_closes_in(
    mpc: SemanticMPC, y_m: float, speed: float, yaw_out: float, steer_out: float
):
    """Ego past the margin-shrunk bound (1.50 m left, 0.0 m right here), stopped or moving,
    heading and steering along the road or outwards: the solve succeeds (a flat 5 cm widening
    failed heading out, a bound closing in regardless of speed failed a stopped ego), and a
    moving ego's plan and bound end inside where it starts; a stopped one may hold."""
    route = straight_route(left_m=0.5 * LANE_W + 0.3, right_m=EGO_HW + 0.1)
    sign = 1.0 if y_m > 0 else -1.0
    ego = ego_at(y_m=y_m, speed_mps=speed, yaw_rad=sign * yaw_out)
    mpc.reset()
    cmd = mpc.make_step(
        ego.model_copy(update={"steer_rad": sign * steer_out}),
        ObjectList(sim_time_s=0.0, tick=0),
        route,
        None,
    )
    ref, sol = mpc.last_reference, mpc.last_solution
    assert ref is not None and sol is not None
    assert cmd.fallback is None, cmd.solver_status
    side, edge = (ref.left_m, y_m) if y_m > 0 else (ref.right_m, -y_m)
    lat_end = sign * sol.states[-1, 1]
    assert side[-1] >= (1.5 if y_m > 0 else 0.0) - 1e-9  # never narrower than the road's
    if speed > 0.0:
        assert side[-1] < edge and lat_end < edge  # closes in, and the plan leads back inside
    else:
        assert lat_end <= edge + 0.02  # stopped: it may hold where it is
    mpc.reset()
