"""Road frame, lane graph and A* route."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.world.road import LaneNode, NoRouteError, astar
from services.world.scenarios import MapSpec, build_map
from tests.world.helpers import make_world


def road(**kw):
    spec = MapSpec.model_validate(
        {
            "kind": "highway",
            "lanes_forward": 3,
            "lanes_backward": 1,
            "length_m": 120,
            "bend_deg": 20,
            **kw,
        }
    )
    return build_map(spec, np.random.default_rng(0), "t")


def test_road_frame_round_trip_on_a_bend():
    r = road()
    s = np.array([5.0, 47.3, 80.0, 110.0])
    d = np.array([-3.0, 0.5, 2.0, -6.0])
    x, y, _ = r.to_xy(s, d)
    for k in range(len(s)):
        s2, d2, _ = r.to_sd(float(x[k]), float(y[k]))
        assert s2 == pytest.approx(s[k], abs=0.05) and d2 == pytest.approx(d[k], abs=0.05)


def test_lanes_are_ordered_right_to_left_with_directions():
    r = road()
    fwd = [ln for ln in r.lanes if ln.direction > 0]
    assert [ln.index for ln in fwd] == [0, 1, 2]
    assert fwd[0].d_m < fwd[1].d_m < fwd[2].d_m
    assert r.lanes[3].direction == -1 and r.lanes[3].d_m > fwd[2].d_m


def test_astar_straight_and_with_lane_changes():
    r = road()
    n0 = r.node_at(0, 5.0)
    same = astar(r, n0, r.node_at(0, 110.0))
    assert {n.lane for n in same} == {0}
    assert [n.seg for n in same] == list(range(n0.seg, r.node_at(0, 110.0).seg + 1))
    two = astar(r, n0, r.node_at(2, 110.0))
    changes = sum(a.lane != b.lane for a, b in itertools.pairwise(two))
    assert changes == 2 and two[-1].lane == 2 and len(two) == len(same)


def test_astar_refuses_the_oncoming_lane():
    r = road()
    with pytest.raises(NoRouteError):
        astar(r, r.node_at(0, 5.0), LaneNode(3, 4))


def test_route_message_blends_a_lane_change():
    w = make_world([], ego={"lane": 0, "goal_lane": 1})
    pts = w.route().points
    lane0, lane1 = w.road.lanes[0].d_m, w.road.lanes[1].d_m
    d = [w.road.to_sd(p.x_m, p.y_m)[1] for p in pts]
    assert d[0] == pytest.approx(lane0, abs=0.05) and d[-1] == pytest.approx(lane1, abs=0.05)
    assert all(b >= a - 1e-6 for a, b in itertools.pairwise(d))  # monotonic, no jumps
    assert max(abs(b - a) for a, b in itertools.pairwise(d)) < 0.5
