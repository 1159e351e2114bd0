"""Every registered behaviour fires at its trigger; IDM against its closed form."""

from __future__ import annotations

import math

import pytest

from services.world.behaviours import BEHAVIOURS, idm_accel
from shared.messages import EventKind
from tests.world.helpers import make_world, urban_map


def test_idm_free_road_and_equilibrium():
    assert idm_accel(0.0, 4.0, math.inf, 0.0) == pytest.approx(1.5)
    assert idm_accel(2.0, 4.0, math.inf, 0.0) == pytest.approx(1.5 * (1 - (2 / 4) ** 4))
    # at the desired speed behind an equal-speed leader at the equilibrium gap s* the IDM
    # acceleration is -a (free term 0, interaction term -a)
    v, T, s0 = 4.0, 1.5, 2.0
    s_star = s0 + v * T
    assert idm_accel(v, v, s_star, v, T=T, s0=s0) == pytest.approx(-1.5)
    # closing fast on a stopped leader: strong braking, clamped at -9
    assert idm_accel(5.0, 5.0, 1.0, 0.0) == -9.0


def test_idm_follower_stops_behind_stopped_car():
    w = make_world(
        [
            {
                "name": "stopped",
                "cls": "car",
                "lane": 1,
                "s_m": 60.0,
                "behaviour": {"kind": "static", "event": "none"},
            },
            {
                "name": "follower",
                "cls": "car",
                "lane": 1,
                "s_m": 20.0,
                "speed_mps": 4.0,
                "behaviour": {"kind": "idm", "idm": {"desired_speed_mps": 5.0}},
            },
        ]
    )
    for _ in range(600):
        w.step(0.0, 0.0)
    stopped, follower = w.agents
    gap = stopped.s_m - follower.s_m - (stopped.length_m + follower.length_m) / 2
    assert follower.speed_mps < 0.05
    assert 0.5 < gap < 4.0


def run_until(world, cond, max_ticks=1200):
    for _ in range(max_ticks):
        if cond(world):
            return True
        world.step(3.0, 0.0)
    return False


TIME_TRIGGER = {"kind": "time", "time_s": 2.0}


def case_idm():
    w = make_world(
        [
            {
                "name": "car",
                "cls": "car",
                "lane": 1,
                "s_m": 30.0,
                "speed_mps": 0.0,
                "behaviour": {"kind": "idm", "idm": {"desired_speed_mps": 4.0}},
            }
        ]
    )
    for _ in range(400):
        w.step(0.0, 0.0)
    assert w.agents[0].speed_mps == pytest.approx(4.0, abs=0.05)
    assert w.anomalies == []


def case_hard_brake():
    w = make_world(
        [
            {
                "name": "lead",
                "cls": "car",
                "lane": 0,
                "s_m": 40.0,
                "speed_mps": 3.0,
                "behaviour": {
                    "kind": "hard_brake",
                    "idm": {"desired_speed_mps": 3.0},
                    "decel_mps2": 6.0,
                    "trigger": TIME_TRIGGER,
                },
            }
        ]
    )
    run_until(w, lambda w: w.time_s >= 1.95)
    assert w.agents[0].phase == "cruise" and w.agents[0].speed_mps == pytest.approx(3.0, abs=0.01)
    w.step(0.0, 0.0)
    w.step(0.0, 0.0)
    (rec,) = w.anomalies
    assert rec.kind == EventKind.HARD_BRAKE and rec.onset_s == pytest.approx(2.0)
    assert w.agents[0].speed_mps == pytest.approx(3.0 - 6.0 * 0.05, abs=1e-6)
    for _ in range(40):
        w.step(0.0, 0.0)
    assert w.agents[0].speed_mps == 0.0 and w.agents[0].phase == "stopped"
    assert rec.end_s is not None and 2.4 < rec.end_s < 2.8


def case_cut_in():
    w = make_world(
        [
            {
                "name": "bike",
                "cls": "two_wheeler",
                "lane": 1,
                "s_m": 20.0,
                "speed_mps": 3.0,
                "behaviour": {
                    "kind": "cut_in",
                    "idm": {"desired_speed_mps": 3.0},
                    "duration_s": 1.0,
                    "min_lead_m": 1.0,
                    "trigger": TIME_TRIGGER,
                },
            }
        ]
    )
    lane0 = w.road.lanes[0].d_m
    run_until(w, lambda w: w.time_s >= 1.95)
    assert w.agents[0].lane == 1
    for _ in range(30):
        w.step(0.0, 0.0)
    (rec,) = w.anomalies
    assert rec.kind == EventKind.CUT_IN and rec.onset_s == pytest.approx(2.0)
    assert w.agents[0].d_m == pytest.approx(lane0, abs=1e-6)
    assert rec.end_s == pytest.approx(3.0, abs=0.06)


def case_walk():
    w = make_world(
        [
            {
                "name": "p",
                "cls": "pedestrian",
                "sidewalk": "right",
                "s_m": 30.0,
                "behaviour": {"kind": "walk", "walk_speed_mps": 1.2},
            }
        ]
    )
    d0 = w.agents[0].d_m
    for _ in range(40):
        w.step(0.0, 0.0)
    a = w.agents[0]
    assert a.s_m == pytest.approx(30.0 + 1.2 * 40 * 0.05, abs=1e-9)  # starts at once
    assert a.d_m == d0 and w.anomalies == []


def _cross_case(kind):
    w = make_world(
        [
            {
                "name": "p",
                "cls": "pedestrian",
                "sidewalk": "right",
                "s_m": 60.0,
                "behaviour": {"kind": kind, "cross_speed_mps": 2.0, "trigger": TIME_TRIGGER},
            }
        ],
        map_=urban_map(crosswalks_s_m=[60.0]),  # a crosswalk crossing needs one
    )
    d0 = w.agents[0].d_m
    run_until(w, lambda w: w.time_s >= 1.95)
    assert w.agents[0].d_m == d0
    for _ in range(300):
        w.step(0.0, 0.0)
    (rec,) = w.anomalies
    assert rec.kind == EventKind.JAYWALK and rec.onset_s == pytest.approx(2.0)
    left = next(s for s in w.road.sidewalks if s.side == "left")
    assert w.agents[0].d_m == pytest.approx(left.centre_d_m, abs=0.11)
    # left the carriageway on the far side: width / speed after the onset
    assert rec.end_s is not None and rec.end_s > 2.0 + (w.road.road_left_m - d0) / 2.0 - 0.5


def case_jaywalk():
    _cross_case("jaywalk")


def case_crosswalk_cross():
    _cross_case("crosswalk_cross")


def case_static():
    w = make_world(
        [
            {
                "name": "cargo",
                "cls": "unknown",
                "lane": 0,
                "s_m": 60.0,
                "behaviour": {
                    "kind": "static",
                    "trigger": {"kind": "distance", "distance_m": 20.0},
                },
            }
        ]
    )
    seen = []

    def cond(w):
        seen.append(
            (
                w.time_s,
                math.hypot(
                    w.agents[0].x_m - w.ego_state().x_m, w.agents[0].y_m - w.ego_state().y_m
                ),
            )
        )
        return w.anomalies[0].onset_s is not None

    assert run_until(w, cond)
    first_in = next(t for t, d in seen if d <= 20.0)
    assert w.anomalies[0].onset_s == pytest.approx(first_in)
    assert w.anomalies[0].kind == EventKind.STATIC_OBSTACLE
    assert w.agents[0].speed_mps == 0.0 and w.agents[0].s_m == 60.0


def case_slow_traffic():
    w = make_world(
        [
            {
                "name": "slow",
                "cls": "car",
                "lane": 0,
                "s_m": 50.0,
                "count": 3,
                "spacing_m": 7.0,
                "speed_mps": 1.0,
                "behaviour": {
                    "kind": "slow_traffic",
                    "idm": {"desired_speed_mps": 1.0},
                    "trigger": {"kind": "time_to_arrival", "tta_s": 5.0},
                },
            }
        ]
    )
    # one event for the group, recorded by the first (rearmost) car
    assert [a.agent_name for a in w.anomalies] == ["slow0"]
    speeds = []

    def cond(w):
        speeds.extend(a.speed_mps for a in w.agents)
        return w.anomalies[0].onset_s is not None

    assert run_until(w, cond)
    ego = w.ego_state()
    assert w.anomalies[0].kind == EventKind.SLOW_TRAFFIC
    assert max(speeds) < 2.0
    gap = w.agents[0].s_m - w.ego_s_m
    assert gap / max(ego.speed_mps, 0.1) <= 5.0 + 0.3


CASES = {
    "idm": case_idm,
    "hard_brake": case_hard_brake,
    "cut_in": case_cut_in,
    "walk": case_walk,
    "jaywalk": case_jaywalk,
    "crosswalk_cross": case_crosswalk_cross,
    "static": case_static,
    "slow_traffic": case_slow_traffic,
}


def test_every_behaviour_has_a_case():
    assert set(CASES) == set(BEHAVIOURS)


@pytest.mark.parametrize("kind", sorted(BEHAVIOURS))
def test_behaviour_fires_at_trigger(kind):
    CASES[kind]()


@pytest.mark.parametrize(
    ("trigger", "check"),
    [
        ({"kind": "distance", "distance_m": 15.0}, "distance"),
        ({"kind": "time_to_arrival", "tta_s": 3.0}, "tta"),
        ({"kind": "time", "time_s": 4.0, "latest_s": 1.5}, "latest"),
    ],
)
def test_trigger_conditions(trigger, check):
    w = make_world(
        [
            {
                "name": "lead",
                "cls": "car",
                "lane": 0,
                "s_m": 60.0,
                "speed_mps": 0.0,
                "behaviour": {
                    "kind": "hard_brake",
                    "idm": {"desired_speed_mps": 0.1},
                    "trigger": trigger,
                },
            }
        ],
        ego={"speed_mps": 3.0},
    )
    log = []
    while w.anomalies[0].onset_s is None:
        a, e = w.agents[0], w.ego_state()
        log.append(
            (
                w.time_s,
                math.hypot(a.x_m - e.x_m, a.y_m - e.y_m),
                (a.s_m - w.ego_s_m) / max(e.speed_mps, 0.1),
            )
        )
        w.step(3.0, 0.0)
    onset = w.anomalies[0].onset_s
    if check == "distance":
        expected = next(t for t, d, _ in log if d <= 15.0)
    elif check == "tta":
        expected = next(t for t, _, tta in log if tta <= 3.0)
    else:
        expected = 1.5
    assert onset == pytest.approx(expected)


def test_an_event_of_an_agent_off_the_map_has_no_onset():
    """A time trigger fires for a car that has driven off the map's end: nobody can see it,
    so no trigger is owed to it (a missed one would count against the method)."""
    car = {
        "cls": "car",
        "lane": 0,
        "speed_mps": 6.0,
        "behaviour": {
            "kind": "hard_brake",
            "idm": {"desired_speed_mps": 6.0},
            "trigger": {"kind": "time", "time_s": 2.0},
        },
    }
    w = make_world([{**car, "name": "seen", "s_m": 60.0}, {**car, "name": "gone", "s_m": 145.0}])
    for _ in range(60):
        w.step(0.0, 0.0)
    assert w.agents[1].s_m > w.road.length_m  # it drove off before its event
    seen, gone = w.anomalies
    assert seen.onset_s == pytest.approx(2.0, abs=0.06)
    assert gone.onset_s is None and w.agents[1].phase != "cruise"  # it braked all the same
