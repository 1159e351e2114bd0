"""Backing off a blocked pass (pure): when it starts, how far it goes, what stops it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.controller.backoff import (
    Backoff,
    BackoffSettings,
    backoff_steer,
    keep_out_reach,
    path_gaps,
    rear_edge_margins,
)
from services.controller.prediction import predict_obstacles
from services.controller.route import RouteGeometry
from services.world.dynamics import EgoDynState, EgoLimits, bicycle_step
from shared.messages import EgoState, ObjectClass, ObjectList, Strategy, TrackedObject
from tests.controller.canned import straight_route

DT = 0.05


def ego(t: float, x: float = 0.0, speed: float = 0.0, yaw: float = 0.0, y: float = 0.0) -> EgoState:
    return EgoState(sim_time_s=t, tick=round(t / DT), x_m=x, y_m=y, yaw_rad=yaw, speed_mps=speed)


def box(x: float, y: float = 0.0, length: float = 1.0, width: float = 1.0) -> TrackedObject:
    return TrackedObject(
        id=1,
        cls=ObjectClass.UNKNOWN,
        x_m=x,
        y_m=y,
        yaw_rad=0.0,
        vx_mps=0.0,
        vy_mps=0.0,
        length_m=length,
        width_m=width,
        confidence=0.5,
    )


def objs(*boxes: TrackedObject) -> ObjectList:
    return ObjectList(sim_time_s=0.0, tick=0, objects=list(boxes))


def test_gaps_are_measured_in_the_ego_frame_within_its_lateral_band() -> None:
    # ego 1.6 m long: its front at 0.8; a 1 m box centred at 4 m: its near side at 3.5
    assert path_gaps(ego(0), objs(box(4.0)), 0.3) == pytest.approx((2.7, math.inf))
    # a 4 m car lined up with the ego, 1.6 m to the side: beside it (half widths 0.45 + 0.9,
    # margin 0.3: 1.65), though its length would reach (0.45 + 2 + 0.3) turned across
    car = box(3.0, y=1.7, length=4.0, width=1.8)
    assert path_gaps(ego(0), objs(car), 0.3) == (math.inf, math.inf)
    across = car.model_copy(update={"yaw_rad": math.pi / 2, "x_m": 5.0})
    assert path_gaps(ego(0), objs(across), 0.3)[0] == pytest.approx(5.0 - 0.8 - 0.9)
    assert path_gaps(ego(0), objs(box(-3.0)), 0.3) == pytest.approx((math.inf, 1.7))
    # beside the band (half widths 0.45 + 0.5, margin 0.3): not in the path
    assert path_gaps(ego(0), objs(box(4.0, y=1.3)), 0.3) == (math.inf, math.inf)
    # heading up the y axis, the box at x=4 is beside, the one at y=4 ahead
    up = ego(0, yaw=math.pi / 2)
    assert path_gaps(up, objs(box(4.0), box(0.0, y=4.0)), 0.3)[0] == pytest.approx(2.7)


def test_keep_outs_that_close_the_way_between_two_objects_block_it() -> None:
    # two 1 m boxes 3 m ahead, 1.5 m either side: beside the box band (0.45 + 0.5 + 0.3 =
    # 1.25), but the SMPC's keep-out around each (sqrt(2) x 0.95 + d_min 0.6 = 1.94) reaches
    # the ego's centre line, so the way between them is closed to its planner
    left, right = box(3.0, y=1.5), box(3.0, y=-1.5)
    assert path_gaps(ego(0), objs(left, right), 0.3) == (math.inf, math.inf)
    ahead, behind = path_gaps(ego(0), objs(left, right), 0.3, keep_out_m=0.6)
    assert ahead == pytest.approx(3.0 - 0.8 - 0.5) and behind == math.inf
    # further out the keep-out does not reach, and behind only boxes count
    assert path_gaps(ego(0), objs(box(3.0, y=2.0)), 0.3, keep_out_m=0.6) == (math.inf,) * 2
    assert path_gaps(ego(0), objs(box(-3.0, y=1.5)), 0.3, keep_out_m=0.6) == (math.inf,) * 2


@pytest.mark.parametrize("ego_yaw", [0.0, 0.3])
@pytest.mark.parametrize("obj_yaw", [0.0, 0.4, math.pi / 4, 1.2, -2.0])
def test_the_keep_out_reach_is_the_smpc_ellipse_seen_across_the_ego(
    ego_yaw: float, obj_yaw: float
) -> None:
    # the SMPC's own ellipse (predict_obstacles), widened by d_min, sampled on its boundary:
    # its widest point across the ego's heading, from its centre
    o = box(3.0, y=1.5, length=2.0, width=1.0).model_copy(update={"yaw_rad": obj_yaw})
    me = ego(0, yaw=ego_yaw)
    c, s, a, b = predict_obstacles(me, [o], 1, 0, 0.1)[0, 0, 2:]
    t = np.linspace(0.0, 2.0 * math.pi, 20001)
    ca, cb = (a + 0.6) * np.cos(t), (b + 0.6) * np.sin(t)
    px, py = ca * c - cb * s, ca * s + cb * c  # offsets from the centre, world frame
    across = -math.sin(ego_yaw) * px + math.cos(ego_yaw) * py
    assert keep_out_reach(me, o, 0.6, 0.0) == pytest.approx(across.max(), abs=1e-6)


def test_a_keep_out_counts_only_for_an_object_centred_ahead_of_the_front() -> None:
    beside = box(0.5, y=1.5)  # its keep-out reaches the centre line, but beside the robot
    assert path_gaps(ego(0), objs(beside), 0.3, keep_out_m=0.6) == (math.inf, math.inf)
    # and a caller that gives no keep-out gets boxes only, whatever the setting
    b = Backoff(BackoffSettings())
    flanks = objs(box(3.0, y=1.5), box(3.0, y=-1.5))
    assert all(b.update(ego(k * DT), flanks, Strategy.OVERTAKE) is None for k in range(100))


@pytest.mark.parametrize(("ahead", "backs_off"), [("keep_out", True), ("boxes", False)])
def test_a_robot_stuck_between_keep_outs_backs_off_unless_told_to_count_boxes_only(
    ahead: str, backs_off: bool
) -> None:
    b = Backoff(BackoffSettings(ahead=ahead))
    flanks = objs(box(3.0, y=1.5), box(3.0, y=-1.5))
    cmds = [b.update(ego(k * DT), flanks, Strategy.OVERTAKE, keep_out_m=0.6) for k in range(100)]
    assert any(c is not None for c in cmds) is backs_off


def run(
    b: Backoff,
    strategy: Strategy | None,
    ahead_x: float = 4.0,
    seconds: float = 10.0,
    behind: float | None = None,
    moves: bool = True,
    geom: RouteGeometry | None = None,
    yaw: float = 0.0,
    y0: float = 0.0,
) -> tuple[list[float | None], float]:
    """Play ``seconds`` of ticks with a robot that moves only when commanded (or, with
    ``moves=False``, not at all), along its heading ``yaw``; the commands and how far along
    its heading it ended (:func:`pose` gives where that is)."""
    d, v, out = 0.0, 0.0, []
    c, s = math.cos(yaw), math.sin(yaw)
    for k in range(round(seconds / DT)):
        boxes = [box(ahead_x * c, y0 + ahead_x * s)]
        boxes += [box(behind * c, y0 + behind * s)] if behind is not None else []
        now = pose(d, yaw, y0, t=k * DT, speed=v)
        cmd = b.update(now, objs(*boxes), strategy, geom)
        v = cmd if cmd is not None and moves else 0.0  # the SMPC would stay put: it is stuck
        d += v * DT
        out.append(cmd)
    return out, d


def pose(d: float, yaw: float = 0.0, y0: float = 0.0, t: float = 0.0, speed: float = 0.0):
    """The robot ``d`` along its heading ``yaw`` from (0, ``y0``)."""
    return ego(t, x=d * math.cos(yaw), y=y0 + d * math.sin(yaw), speed=speed, yaw=yaw)


def test_a_stuck_pass_backs_off_once_its_distance_then_waits_for_the_cooldown() -> None:
    st = BackoffSettings()
    b = Backoff(st)
    cmds, x = run(b, Strategy.OVERTAKE, seconds=st.stuck_s + st.distance_m / st.speed_mps + 1.0)
    first = next(i for i, c in enumerate(cmds) if c is not None)
    assert first * DT == pytest.approx(st.stuck_s, abs=DT)  # after stuck_s of standstill
    backing = [c for c in cmds if c is not None]
    assert set(backing) == {-st.speed_mps} and b.count == 1
    assert x == pytest.approx(-st.distance_m, abs=st.speed_mps * DT)  # then it stops
    assert not b.active and cmds[-1] is None


@pytest.mark.parametrize("strategy", [None, Strategy.YIELD, Strategy.STOP, Strategy.FOLLOW])
def test_waiting_strategies_never_back_off(strategy: Strategy | None) -> None:
    cmds, x = run(Backoff(BackoffSettings()), strategy)
    assert all(c is None for c in cmds) and x == 0.0


def test_nothing_close_ahead_or_something_close_behind_means_no_back_off() -> None:
    cmds, _ = run(Backoff(BackoffSettings()), Strategy.NUDGE, ahead_x=9.0)  # 7.7 m: not blocked
    assert all(c is None for c in cmds)
    cmds, _ = run(Backoff(BackoffSettings()), Strategy.NUDGE, behind=-2.0)  # 0.7 m behind
    assert all(c is None for c in cmds)


def test_backing_stops_short_of_what_is_behind() -> None:
    st = BackoffSettings()
    b = Backoff(st)
    _, x = run(b, Strategy.OVERTAKE, behind=-3.5)  # 2.2 m behind: room for 1.2 m, not 2.5
    assert b.count >= 1
    assert -1.2 - st.speed_mps * DT <= x < -1.0


def test_a_hopeless_pass_backs_off_at_most_max_per_episode_times() -> None:
    st = BackoffSettings(max_per_episode=2, cooldown_s=1.0, distance_m=0.5)
    b = Backoff(st)
    # the robot never moves forward again (the SMPC stays stuck), so it is stuck again each time
    run(b, Strategy.OVERTAKE, ahead_x=3.0, seconds=40.0)
    assert b.count == 2
    b.reset()  # a new episode may again
    assert b.count == 0 and not b.active


def test_a_strategy_change_ends_a_back_off_and_disabled_never_starts_one() -> None:
    st = BackoffSettings()
    b = Backoff(st)
    cmds, _ = run(b, Strategy.OVERTAKE, seconds=st.stuck_s + 0.5)
    assert cmds[-1] == -st.speed_mps and b.active
    assert b.update(ego(10.0, x=-0.2, speed=-st.speed_mps), objs(box(4.0)), Strategy.YIELD) is None
    assert not b.active
    cmds, _ = run(Backoff(BackoffSettings(enabled=False)), Strategy.OVERTAKE)
    assert all(c is None for c in cmds)


def test_after_a_back_off_the_next_waits_for_the_cooldown() -> None:
    st = BackoffSettings(cooldown_s=8.0, distance_m=0.5)
    b = Backoff(st)
    cmds, _ = run(b, Strategy.OVERTAKE, ahead_x=3.0, seconds=20.0)
    starts = [
        i * DT for i, c in enumerate(cmds) if c is not None and (i == 0 or cmds[i - 1] is None)
    ]
    assert len(starts) == 2
    # the first ends 1 s after it began (0.5 m at 0.5 m/s); the robot stands still again at
    # once, but the next waits out the 8 s cooldown, not only the 3 s of standstill
    assert starts[1] - starts[0] == pytest.approx(1.0 + st.cooldown_s, abs=2 * DT)


def test_a_back_off_that_does_not_move_the_robot_ends_after_its_time_limit() -> None:
    st = BackoffSettings()
    b = Backoff(st)
    cmds, x = run(b, Strategy.OVERTAKE, seconds=st.stuck_s + 20.0, moves=False)
    backing = sum(c is not None for c in cmds[: round((st.stuck_s + 15.0) / DT)])
    limit_s = 2.0 * st.distance_m / st.speed_mps + 1.0  # twice the nominal time, and 1 s
    assert x == 0.0 and backing * DT == pytest.approx(limit_s, abs=2 * DT)


def test_the_road_edge_behind_counts_as_something_behind() -> None:
    """A straight road along +x, 1.75 m of it to the right of the robot's lane centre and
    5.25 m to the left. Turned towards one edge, backing up takes the robot to the other."""
    st = BackoffSettings()
    road = RouteGeometry(straight_route(left_m=5.25, right_m=1.75))  # (extended behind x=0)
    # straight in the lane: room behind, it backs off its whole distance, as without a road
    b = Backoff(st)
    _, d = run(b, Strategy.OVERTAKE, geom=road)
    assert b.count >= 1 and d <= -st.distance_m
    for yaw, y0 in ((0.5, -0.9), (-0.5, 4.4)):  # near the right edge, then the left one
        # one metre back would put a rear corner 0.4 m off the road; without the road it
        # backs off, with it it does not
        assert rear_edge_margins(pose(0.0, yaw, y0), road, st.clear_behind_m).min() < -0.3
        b = Backoff(st)
        run(b, Strategy.OVERTAKE, yaw=yaw, y0=y0)
        assert b.count == 1
        b = Backoff(st)
        cmds, d = run(b, Strategy.OVERTAKE, geom=road, yaw=yaw, y0=y0)
        assert b.count == 0 and all(c is None for c in cmds) and d == 0.0
    # turned, in the middle of the lane: it starts, and stops as soon as one metre more would
    # take the right rear corner over the edge (at 1.03 m: 0.479 m to the side per metre)
    b = Backoff(st)
    _, d = run(b, Strategy.OVERTAKE, geom=road, yaw=0.5, seconds=st.stuck_s + 6.0)
    assert b.count == 1 and d == pytest.approx(-1.03, abs=st.speed_mps * DT)
    after = rear_edge_margins(pose(d, 0.5), road, st.clear_behind_m).min()
    assert -st.speed_mps * DT < after < 0.0
    assert rear_edge_margins(pose(d, 0.5), road, 0.0).min() > 0.4  # itself well inside


def test_a_corner_already_over_the_edge_does_not_stop_a_parallel_back_off() -> None:
    """Straight along the road with a rear corner 5 cm over the right edge (the SMPC's
    widened corridor allows that): backing parallel to the edge makes nothing worse."""
    st = BackoffSettings()
    road = RouteGeometry(straight_route(left_m=5.25, right_m=1.75))
    y0 = -1.75 + 0.45 - 0.05
    assert rear_edge_margins(pose(0.0, 0.0, y0), road, 0.0).min() == pytest.approx(-0.05)
    b = Backoff(st)
    _, d = run(b, Strategy.OVERTAKE, geom=road, y0=y0)
    assert b.count >= 1 and d <= -st.distance_m


def reverse_with(b: Backoff, yaw0: float, seconds: float) -> list[float]:
    """The world's own bicycle (services/world/dynamics.py) reversing at the back-off's speed
    and steering for ``seconds`` from heading ``yaw0`` on a road along +x: its headings."""
    lim, geom, st = EgoLimits(), RouteGeometry(straight_route()), b.settings
    dyn, yaws = EgoDynState(10.0, 0.0, yaw0), []
    for k in range(round(seconds / DT)):
        now = ego(k * DT, x=dyn.x_m, y=dyn.y_m, yaw=dyn.yaw_rad, speed=dyn.speed_mps)
        steer = b.steer(now, geom, -st.speed_mps, 0.5)
        dyn = bicycle_step(dyn, -st.speed_mps, steer, DT, lim)
        yaws.append(dyn.yaw_rad)
    return yaws


@pytest.mark.parametrize("yaw0", [-0.3, 0.25])
def test_backing_off_brings_a_turned_robot_back_in_line_with_the_road(yaw0: float) -> None:
    st = BackoffSettings()
    seconds = st.distance_m / st.speed_mps  # one full back-off
    yaws = reverse_with(Backoff(st), yaw0, seconds)
    assert abs(yaws[-1]) < 0.15 * abs(yaw0)
    assert np.all(np.diff(np.abs(yaws)) <= 1e-12) and np.all(np.sign(yaws) == np.sign(yaw0))
    # gain 0 is the rule before: straight back, still turned
    straight = reverse_with(Backoff(BackoffSettings(heading_gain_per_s=0.0)), yaw0, seconds)
    assert straight[-1] == pytest.approx(yaw0, abs=1e-9)


def test_the_back_off_steering_measures_the_heading_error_the_short_way_round() -> None:
    # the road heading (almost) -x, the robot 0.2 rad off it across the +-pi seam
    me = ego(0, yaw=-math.pi + 0.1)
    steer = backoff_steer(me, math.pi - 0.1, -0.5, 0.5, 0.5)
    # error +0.2: reversing, a yaw rate of v tan(steer) / wheelbase < 0 takes it down
    assert steer == pytest.approx(math.atan(0.5 * 0.2 * me.wheelbase_m / 0.5))
    assert backoff_steer(me, math.pi - 0.1, -0.5, 0.0, 0.5) == 0.0  # gain 0
    assert backoff_steer(me, math.pi - 0.1, 0.0, 0.5, 0.5) == 0.0  # not reversing
    assert backoff_steer(ego(0, yaw=1.0), 0.0, -0.5, 0.5, 0.3) == 0.3  # the steering limit
