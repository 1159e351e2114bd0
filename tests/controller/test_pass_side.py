"""Which side the overtake passes on (pure): the rule's table, one case per line of it."""

from __future__ import annotations

import pytest

from services.controller.prediction import Track
from services.controller.reference import _pass_side
from shared.messages import ObjectClass, TrackedObject

LANE = 3.5
HW = 0.45  # half the ego's width
REACH = 16.8  # half the ego's length + pass_clearance_m + transition_m of the overtake template


def track(s: float, lat: float, vs: float = 0.0, length: float = 4.3, width: float = 1.8):
    obj = TrackedObject(
        id=int(s * 10),
        cls=ObjectClass.CAR,
        x_m=s,
        y_m=lat,
        yaw_rad=0.0,
        vx_mps=vs,
        vy_mps=0.0,
        length_m=length,
        width_m=width,
        confidence=0.9,
    )
    return Track(obj, s, lat, vs, 0.0, 0.5 * length, 0.5 * width)


CARGO = track(20.0, 0.0, length=1.4, width=1.4)
BOTH = (1.5 * LANE, 1.5 * LANE)  # a lane either side of the route, room for the ego's centre


def side(l_e: float, others=(), rooms=BOTH) -> float:
    return _pass_side([CARGO, *others], CARGO, l_e, LANE, REACH, HW, rooms)


def test_with_a_lane_either_side_and_nothing_standing_in_them_the_pass_goes_left() -> None:
    assert side(0.0) == 1.0
    assert side(0.0, [track(22.0, -LANE)]) == 1.0  # standing in the right lane: left is free
    assert side(0.0, [track(22.0, LANE, vs=5.0)]) == 1.0  # moving traffic decides nothing


def test_a_lane_only_on_one_side_decides_wherever_the_ego_stands() -> None:
    leftmost = (0.5 * LANE, 1.5 * LANE)  # keyframes 5015: the road's edge left of the lane
    assert side(0.0, rooms=leftmost) == -1.0
    assert side(0.5, rooms=leftmost) == -1.0  # even leaning left
    assert side(0.0, rooms=leftmost[::-1]) == 1.0
    # with neither, the side with more room (ties: left)
    assert side(0.0, rooms=(0.6 * LANE, 0.8 * LANE)) == -1.0
    assert side(0.0, rooms=(0.8 * LANE, 0.6 * LANE)) == 1.0
    assert side(0.0, rooms=(0.7 * LANE, 0.7 * LANE)) == 1.0


def test_the_free_side_wins_over_a_blocked_one_wherever_the_ego_stands() -> None:
    lead = track(22.0, LANE)  # highway-brake 1001: the lead braked to a stop beside the cargo
    assert side(0.0, [lead]) == -1.0
    assert side(0.4, [lead]) == -1.0  # out a tenth of a lane towards the blocked side
    assert side(-0.4, [track(22.0, -LANE)]) == 1.0
    # beyond the reach along the road it blocks nothing
    far = track(20.0 + CARGO.half_length_m + 2.15 + REACH + 1.0, LANE)
    assert side(0.0, [far]) == 1.0


@pytest.mark.parametrize(
    "others", [(), [track(22.0, LANE), track(18.0, -LANE)]], ids=["neither", "both"]
)
def test_otherwise_an_ego_out_a_tenth_of_a_lane_keeps_its_side(others) -> None:
    assert side(0.4, others) == 1.0
    assert side(-0.4, others) == -1.0
    assert side(0.3, others) == 1.0 and side(-0.3, others) == 1.0  # inside the tenth: left
