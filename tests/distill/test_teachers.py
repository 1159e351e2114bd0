"""The privileged teacher's rules on hand-made scenes."""

from __future__ import annotations

from dataclasses import replace

import pytest

from eamp.distill.scene import AgentRel, Scene
from eamp.distill.teachers import (
    UnknownTeacherError,
    left_lane_looks_free,
    make_teacher,
    rule_strategy,
)
from shared.messages import Strategy


def agent(name: str = "a", **kw) -> AgentRel:
    base = dict(
        id=1,
        name=name,
        cls="car",
        behaviour="idm",
        phase="follow",
        ds_m=20.0,
        dd_m=0.0,
        gap_m=17.0,
        speed_mps=3.0,
        v_lat_mps=0.0,
        width_m=1.8,
        length_m=4.5,
        lane_offset=0,
        in_path=True,
    )
    base.update(kw)
    return AgentRel(**base)


def scene(*agents: AgentRel, left_lane: int | None = 1, speed: float = 3.0) -> Scene:
    return Scene(
        time_s=5.0,
        ego_speed_mps=speed,
        ego_lane=0,
        ego_lane_width_m=3.5,
        left_lane=left_lane,
        room_left_m=3.5,
        room_right_m=0.5,
        agents=tuple(agents),
        anomaly_kind=None,
        anomaly_agent=None,
        anomaly_age_s=None,
        map_kind="highway",
        variant="test",
    )


def test_free_road_cruises_and_a_near_lead_is_followed():
    assert rule_strategy(scene())[0] == Strategy.CRUISE
    assert rule_strategy(scene(agent(gap_m=12.0)))[0] == Strategy.FOLLOW
    assert rule_strategy(scene(agent(gap_m=30.0)))[0] == Strategy.CRUISE
    assert rule_strategy(scene(agent(gap_m=12.0, in_path=False, dd_m=3.5)))[0] == Strategy.CRUISE


def test_crossing_pedestrian_near_stops_far_yields():
    ped = agent("p", cls="pedestrian", behaviour="jaywalk", phase="crossing", width_m=0.6)
    assert rule_strategy(scene(replace(ped, gap_m=8.0)))[0] == Strategy.STOP
    assert rule_strategy(scene(replace(ped, gap_m=20.0)))[0] == Strategy.YIELD
    # approaching the corridor from the right, still off it
    off = replace(ped, gap_m=8.0, in_path=False, dd_m=-3.0, v_lat_mps=1.5)
    assert rule_strategy(scene(off))[0] == Strategy.STOP
    # walking away from the corridor: no conflict
    away = replace(off, v_lat_mps=-1.5)
    assert rule_strategy(scene(away))[0] == Strategy.CRUISE
    # a pedestrian strolling on the sidewalk is not crossing
    assert rule_strategy(scene(replace(ped, phase="walk", in_path=False, dd_m=-5)))[0] == (
        Strategy.CRUISE
    )


def test_static_obstacle_nudge_overtake_or_stop():
    ob = agent("o", cls="unknown", behaviour="static", phase="static", speed_mps=0.0)
    assert rule_strategy(scene(replace(ob, width_m=0.8)))[0] == Strategy.NUDGE
    assert rule_strategy(scene(replace(ob, width_m=1.5)))[0] == Strategy.OVERTAKE
    assert rule_strategy(scene(replace(ob, width_m=1.5), left_lane=None))[0] == Strategy.STOP
    busy = agent("l", lane_offset=1, dd_m=3.5, in_path=False, ds_m=10.0)
    assert rule_strategy(scene(replace(ob, width_m=1.5), busy))[0] == Strategy.STOP


def test_hard_brake_cut_in_and_slow_traffic():
    lead = agent("lead", behaviour="hard_brake", phase="braking")
    busy = agent("l", lane_offset=1, dd_m=3.5, in_path=False, ds_m=5.0)
    assert rule_strategy(scene(lead))[0] == Strategy.OVERTAKE
    assert rule_strategy(scene(replace(lead, gap_m=5.0), busy))[0] == Strategy.STOP
    assert rule_strategy(scene(lead, busy))[0] == Strategy.FOLLOW
    cut = agent("c", cls="two_wheeler", behaviour="cut_in", phase="cutting", lane_offset=1)
    assert rule_strategy(scene(replace(cut, gap_m=3.0)))[0] == Strategy.YIELD
    assert rule_strategy(scene(replace(cut, gap_m=12.0)))[0] == Strategy.FOLLOW
    slow = agent("s", behaviour="slow_traffic", phase="slow", speed_mps=1.0)
    assert rule_strategy(scene(slow))[0] == Strategy.OVERTAKE
    assert rule_strategy(scene(slow, left_lane=None))[0] == Strategy.FOLLOW


def test_the_teacher_is_deliberately_blind_behind():
    """Traffic closing in from more than 3 m behind is missed (a documented imperfection)."""
    behind = agent("l", lane_offset=1, dd_m=3.5, in_path=False, ds_m=-6.0, speed_mps=6.0)
    assert left_lane_looks_free(scene(behind))
    assert not left_lane_looks_free(scene(replace(behind, ds_m=-2.0)))


def test_unknown_teacher_lists_known():
    with pytest.raises(UnknownTeacherError, match="privileged"):
        make_teacher("oracle")
