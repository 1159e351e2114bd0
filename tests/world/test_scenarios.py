"""Every shipped scenario loads, draws and runs; bad files get errors naming file and field."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest

from services.world.autopilot import PurePursuit
from services.world.scenarios import (
    Scenario,
    ScenarioError,
    instantiate,
    list_scenarios,
    load_scenario,
)
from services.world.sim import World
from shared.messages import EventKind

MAIN = ["logistics-easy", "logistics-medium", "logistics-hard", "highway-brake"]


def test_shipped_set():
    assert set([*MAIN, "keyframes"]) <= set(list_scenarios())


@pytest.mark.parametrize("name", list_scenarios())
def test_scenario_loads_and_runs(name):
    sc = load_scenario(name)
    assert sc.name == name and sc.version >= 1
    for seed in (0, 1):
        w = World.from_scenario(name, seed)
        route = w.route()
        assert len(route.points) >= 2
        assert all(p.left_bound_m > 0 and p.right_bound_m > 0 for p in route.points)
        pp = PurePursuit(route, 3.5)
        for _ in range(100):
            w.step(*pp.command(w.ego_state()))
        assert w.perceive().tick == w.tick == 100 or w.done


@pytest.mark.parametrize("name", MAIN)
def test_main_scenarios_have_a_110m_route_and_anomalies(name):
    w = World.from_scenario(name, 0)
    assert w.goal_s_m - w.start_s_m == pytest.approx(110.0)
    assert 4.0 <= w.speed_limit_mps <= 5.0
    assert w.anomalies, "every main scenario scripts at least one anomaly"


def test_highway_brake_matches_the_paper_setup():
    w = World.from_scenario("highway-brake", 0)
    assert len([ln for ln in w.road.lanes if ln.direction > 0]) >= 2  # a lane change is possible
    kinds = {a.kind for a in w.anomalies}
    assert kinds == {EventKind.STATIC_OBSTACLE, EventKind.HARD_BRAKE}
    assert any(a.behaviour == "idm" for a in w.agents)  # regular traffic


def test_seed_randomises_within_ranges():
    a = World.from_scenario("logistics-medium", 0)
    b = World.from_scenario("logistics-medium", 1)
    assert [x.s_m for x in a.agents] != [x.s_m for x in b.agents]


def test_keyframes_cover_every_event_kind_on_both_maps():
    sc = load_scenario("keyframes")
    covered: dict[str, set[EventKind]] = {"highway": set(), "urban": set()}
    for lay in sc.layouts:
        one = Scenario.model_validate(
            {
                "name": "k",
                "map": lay.map.model_dump(),
                "ego": lay.ego.model_dump(),
                "agents": [
                    a.model_dump() | {"behaviour": a.behaviour.model_dump()} for a in lay.agents
                ],
            }
        )
        w = World(instantiate(one, 0))
        covered[lay.map.kind] |= {r.kind for r in w.anomalies}
    assert covered["highway"] == set(EventKind)
    assert covered["urban"] == set(EventKind)


def write(tmp_path, text, suffix=".toml"):
    p = tmp_path / f"bad{suffix}"
    p.write_text(text)
    return p


GOOD = """
name = "t"
[map]
kind = "urban"
[[agents]]
name = "a"
cls = "car"
lane = 0
s_m = 30
behaviour = { kind = "idm" }
"""


def test_valid_minimal_file(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD))
    assert sc.name == "t" and len(sc.agents) == 1


@pytest.mark.parametrize(
    ("text", "field", "expected"),
    [
        (GOOD.replace('cls = "car"', 'cls = "truck"'), "agents.0.cls", "car"),
        (GOOD.replace("s_m = 30", "s_m = [40, 30]"), "agents.0.s_m", "lo <= hi"),
        (GOOD.replace('kind = "idm"', 'kind = "teleport"'), "agents.0.behaviour", "cut_in"),
        (GOOD.replace("lane = 0\n", ""), "agents.0", "exactly one of 'lane'"),
        (GOOD.replace('kind = "urban"', 'kind = "urban"\nlanes = 3'), "map.lanes", "Extra"),
        (
            GOOD.replace('{ kind = "idm" }', '{ kind = "idm", idm = { speed = 3 } }'),
            "agents.0.behaviour",
            "speed",
        ),
        (GOOD.replace("lane = 0", "lane = 7"), "lane 7", "number of lanes"),
        # magnitudes and sizes have a sign
        (GOOD.replace("s_m = 30", "s_m = 30\nspeed_mps = -3"), "agents.0.speed_mps", ">= 0"),
        (GOOD.replace("s_m = 30", "s_m = 30\nspacing_m = [-2, 5]"), "spacing_m", ">= 0"),
        (GOOD.replace("s_m = 30", "s_m = 30\nwidth_m = 0"), "agents.0.width_m", "> 0"),
        (GOOD.replace('kind = "urban"', 'kind = "urban"\nlength_m = -50'), "map.length_m", "> 0"),
        (
            GOOD.replace('{ kind = "idm" }', '{ kind = "idm", idm = { desired_speed_mps = -4 } }'),
            "agents.0.behaviour",
            ">= 0",
        ),
        # checks across fields: the ego's goal lane, its start and an agent beyond the map
        (GOOD + "[ego]\ngoal_lane = 5\n", "ego.goal_lane 5", "forward lane"),
        (GOOD + "[ego]\nstart_s_m = 500\n", "ego.start_s_m 500", "before the end of the map"),
        (GOOD.replace("s_m = 30", "s_m = 400"), "s_m 400", "beyond the end of the map"),
        (GOOD.replace("s_m = 30", "s_from_ego_m = 400"), "s_from_ego_m 400", "beyond the end"),
        # zero where the behaviour divides by it
        (
            GOOD.replace('{ kind = "idm" }', '{ kind = "cut_in", duration_s = 0 }'),
            "agents.0.behaviour",
            "> 0",
        ),
        (
            GOOD.replace('{ kind = "idm" }', '{ kind = "slow_traffic", stop_go_period_s = 0 }'),
            "agents.0.behaviour",
            "> 0",
        ),
        # NaN and infinity are valid TOML floats, not valid sizes or positions
        (GOOD.replace('"urban"', '"urban"\nlength_m = nan', 1), "map.length_m", "finite"),
        (GOOD.replace('"urban"', '"urban"\nmedian_m = inf', 1), "map.median_m", "finite"),
        (GOOD.replace("s_m = 30", "s_m = [30, inf]"), "agents.0.s_m", "finite"),
        (GOOD + "[ego]\nlimits = { length_m = inf }\n", "ego.limits.length_m", "finite"),
        (
            GOOD.replace('{ kind = "idm" }', '{ kind = "idm", idm = { desired_speed_mps = nan } }'),
            "agents.0.behaviour",
            "finite",
        ),
        # a count is an integer (or a range of them), and not one that freezes the machine
        (GOOD.replace("s_m = 30", "s_m = 30\ncount = { a = 1 }"), "agents.0.count", "integer"),
        (GOOD.replace("s_m = 30", "s_m = 30\ncount = [2]"), "agents.0.count", "integer"),
        (GOOD.replace("s_m = 30", "s_m = 30\ncount = 2.5"), "agents.0.count", "integer"),
        (GOOD.replace("s_m = 30", "s_m = 30\ncount = 100000000"), "agents.0.count", "at most"),
    ],
)
def test_validation_errors_name_file_field_and_expectation(tmp_path, text, field, expected):
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert str(p) in msg and field in msg and expected in msg
    assert "Spec(" not in msg  # no repr of a whole section instead of the offending value


def test_mistakes_across_fields_are_named_all_at_once(tmp_path):
    """A file with several such mistakes needs one run to see them, not one per mistake."""
    text = GOOD.replace("lane = 0", "lane = 7") + "[ego]\ngoal_lane = 5\nstart_s_m = 500\n"
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, text))
    msg = str(err.value)
    for part in ("ego.goal_lane 5", "ego.start_s_m 500", "agents[0] (a).lane 7 >= number"):
        assert part in msg
    assert msg.count("; ") == 2


def test_a_file_that_is_not_utf8_is_named_not_a_traceback(tmp_path):
    p = tmp_path / "latin.toml"
    p.write_bytes(GOOD.encode() + b"# caf\xe9\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    assert str(p) in str(err.value) and "not UTF-8" in str(err.value)


def test_a_value_that_is_neither_a_number_nor_a_range_is_one_error(tmp_path):
    """pydantic reports it once per member of the union; the user made one mistake."""
    p = write(tmp_path, GOOD.replace("s_m = 30", 's_m = 30\nspeed_mps = "fast"'))
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert "(1 error(s))" in msg and msg.count("speed_mps") == 1
    assert "field 'agents.0.speed_mps': expected a finite number or a [lo, hi] pair" in msg
    assert "tuple[" not in msg


def test_a_value_that_fits_no_member_of_another_union_is_one_error_too(tmp_path):
    """``event`` is an event kind or "none": one line listing both, without type tags."""
    p = write(tmp_path, GOOD.replace('{ kind = "idm" }', '{ kind = "idm", event = "bogus" }'))
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert "(1 error(s))" in msg
    line = next(x for x in msg.splitlines() if "event" in x)
    assert line.startswith("  field 'agents.0.behaviour.event': Input should be 'jaywalk'")
    assert line.endswith(" or 'none' (got 'bogus')")
    assert "str-enum" not in msg and "literal[" not in msg


CROSSING = """
name = "c"
[map]
kind = "urban"
length_m = 100
crosswalks_s_m = [[40, 48]]
[[agents]]
name = "ped"
cls = "pedestrian"
sidewalk = "right"
s_m = S
behaviour = { kind = "crosswalk_cross" }
"""


@pytest.mark.parametrize("s_m", ["[44, 52]", "49", "[20, 38.6]"])
def test_a_crosswalk_crossing_whose_range_meets_a_crosswalk_loads(tmp_path, s_m):
    load_scenario(write(tmp_path, CROSSING.replace("S\n", s_m + "\n")))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (CROSSING.replace("S\n", "70\n"), "agents[0] (ped).s_m 70.0 never meets a crosswalk"),
        (
            CROSSING.replace("s_m = S\n", "s_from_ego_m = 60\n"),
            "s_from_ego_m 60.0 (s 65 with ego.start_s_m 5.0) never meets a crosswalk",
        ),
        (
            CROSSING.replace("S\n", "44\n").replace("[[40, 48]]", "[]"),
            "map.crosswalks_s_m is empty",
        ),
    ],
)
def test_a_crosswalk_crossing_away_from_every_crosswalk_is_an_error(tmp_path, text, expected):
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError, match=re.escape(expected)):
        load_scenario(p)


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("s_m = 30", "s_m = [[1, 2], 3]", "agents.0.s_m"),
        ('kind = "urban"', 'kind = "urban"\ncrosswalks_s_m = [40, "x"]', "map.crosswalks_s_m"),
        ('{ kind = "idm" }', '{ kind = "hard_brake", decel_mps2 = "fast" }', "decel_mps2"),
    ],
)
def test_a_bad_range_anywhere_names_its_field(tmp_path, old, new, field):
    """In a list, in a behaviour or nested: one line, no crash, no type names."""
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, GOOD.replace(old, new)))
    msg = str(err.value)
    assert field in msg and "number or a [lo, hi] pair" in msg and "tuple[" not in msg


VARIANT = """
[[variants]]
name = "{name}"
map = {{ kind = "urban", length_m = 100, crosswalks_s_m = [50] }}
[[variants.agents]]
name = "{name}-ped"
cls = "pedestrian"
sidewalk = "right"
s_m = {s}
behaviour = {{ kind = "crosswalk_cross" }}
"""


def test_the_crosswalk_check_applies_to_every_variant(tmp_path):
    text = 'name = "v"\n' + VARIANT.format(name="ok", s=50) + VARIANT.format(name="off", s=80)
    with pytest.raises(ScenarioError, match=re.escape("variants.1") + "(?s:.*)off-ped"):
        load_scenario(write(tmp_path, text))
    load_scenario(write(tmp_path, 'name = "v"\n' + VARIANT.format(name="ok", s=50)))


def test_a_whole_file_check_says_scenario_not_a_placeholder(tmp_path):
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, 'name = "bare"\n'))
    assert "  scenario: " in str(err.value) and "missing 'map'" in str(err.value)
    assert "<root>" not in str(err.value)


def test_yaml_and_syntax_errors(tmp_path):
    y = write(tmp_path, "name: y\nmap:\n  kind: highway\n  lanes_forward: 0\n", ".yaml")
    with pytest.raises(ScenarioError, match=r"map\.lanes_forward"):
        load_scenario(y)
    t = write(tmp_path, "name = [unclosed\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(t)


def test_unknown_scenario_lists_known():
    with pytest.raises(ScenarioError, match="logistics-easy"):
        load_scenario("no-such-scenario")


@pytest.mark.parametrize("name", ["logistics-easy", "logistics-medium"])
def test_scenarios_are_not_impossible(name):
    """A cautious lane keeper (brakes for what it perceives, never changes lanes) finishes."""
    from services.world.autopilot import CautiousPursuit

    w = World.from_scenario(name, 0)
    d = CautiousPursuit(w.route(), 3.8)
    while not w.done:
        w.step(*d.command_with_objects(w.ego_state(), w.perceive()))
    assert w.outcome.state == "success", w.outcome.reason
    assert all(a.onset_s is not None for a in w.anomalies)


def test_a_scenario_without_a_suffix_is_yaml_or_else_toml(tmp_path):
    """A pipe (/dev/stdin) has no name to tell TOML by: text that is no YAML table but a TOML
    one is read as TOML; anything else is YAML, and its YAML error is the one reported."""
    from services.world.scenarios import parse_scenario, scenario_format

    pipe = Path("/dev/stdin")
    assert scenario_format(GOOD, pipe) == "toml" and parse_scenario(GOOD, pipe).name == "t"
    yaml_text = "name: y\nmap: {kind: urban}\n"
    assert scenario_format(yaml_text, pipe) == "yaml"
    assert parse_scenario(yaml_text, pipe).name == "y"
    assert scenario_format("name: [unclosed\n", pipe) == "yaml"
    with pytest.raises(ScenarioError, match="not valid YAML"):
        parse_scenario("name: [unclosed\n", pipe)
    assert scenario_format(yaml_text, Path("x.toml")) == "toml"  # a name decides


def test_yaml_scenario_equals_its_toml_twin(tmp_path):
    y = write(
        tmp_path,
        "name: t\nmap:\n  kind: urban\nagents:\n  - name: a\n    cls: car\n    lane: 0\n"
        "    s_m: 30\n    behaviour: {kind: idm}\n",
        ".yaml",
    )
    t = write(tmp_path, GOOD)
    wy, wt = World.from_scenario(y, 5), World.from_scenario(t, 5)
    assert wy.state_digest() == wt.state_digest()
    for _ in range(20):
        wy.step(3.0, 0.0)
        wt.step(3.0, 0.0)
    assert wy.state_digest() == wt.state_digest()


def test_group_members_are_spaced_one_after_another(tmp_path):
    """``spacing_m`` is the distance between consecutive members, drawn per gap, so members
    never swap order or overlap (it was once the n-th draw times n)."""
    text = GOOD.replace("s_m = 30", "s_m = 20\ncount = 5\nspacing_m = [6.5, 8.0]")
    sc = load_scenario(write(tmp_path, text))
    for seed in range(20):
        s = [a.s_m for a in instantiate(sc, seed).agents]
        assert len(s) == 5 and s[0] == 20.0
        gaps = [b - a for a, b in itertools.pairwise(s)]
        assert all(6.5 <= g <= 8.0 for g in gaps), (seed, gaps)


def test_a_folder_named_like_a_shipped_scenario_does_not_shadow_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "highway-brake").mkdir()
    assert load_scenario("highway-brake").name == "highway-brake"
    with pytest.raises(ScenarioError, match="is a folder"):
        load_scenario(str(tmp_path / "highway-brake"))


def test_a_stray_file_named_like_a_shipped_scenario_does_not_shadow_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "highway-brake").write_text(GOOD)  # TOML without the suffix: it would load
    assert load_scenario("highway-brake").name == "highway-brake"
    (tmp_path / "mine").write_text("name: mine\nmap: {kind: urban}\n")
    assert load_scenario("mine").name == "mine"  # a bare name that is not shipped: the file
    assert load_scenario("./highway-brake").name == "t"  # the file, named as a path


def test_a_path_without_its_suffix_finds_the_scenario_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.toml").write_text(GOOD)
    (tmp_path / "yours.yaml").write_text("name: yours\nmap: {kind: urban}\n")
    assert load_scenario("./mine").name == "t" and load_scenario("mine").name == "t"
    assert load_scenario("yours").name == "yours"
    (tmp_path / "logistics-easy.toml").write_text(GOOD)
    assert load_scenario("logistics-easy").name == "logistics-easy"  # the shipped one wins
    assert load_scenario("./logistics-easy").name == "t"  # the local file, named as a path
    with pytest.raises(ScenarioError, match=r"^\./nothere: scenario file not found \(nor with"):
        load_scenario("./nothere")


def test_a_scenario_without_agents_draws_and_renders(tmp_path):
    text = 'name = "empty"\n[map]\nkind = "highway"\nlanes_backward = 0\n'
    w = World.from_scenario(write(tmp_path, text), 0)
    assert w.n == 0
    assert w.render_bev(px_per_m=2.0).ndim == 3


def test_signs_are_checked_after_type_coercion_and_oncoming_agents_may_drive_in(tmp_path):
    y = write(
        tmp_path,
        "name: y\nmap: {kind: urban}\nagents:\n"
        "  - {name: a, cls: car, lane: 0, s_m: 30, speed_mps: '-3', behaviour: {kind: idm}}\n",
        ".yaml",
    )
    with pytest.raises(ScenarioError, match=r"agents\.0\.speed_mps.*>= 0"):
        load_scenario(y)
    # an oncoming car beyond the end of a 150 m map drives onto it; so may one behind the start
    ok = GOOD.replace("lane = 0\ns_m = 30", "lane = 1\ns_m = [160, 170]")
    ok += '[[agents]]\nname = "b"\ncls = "car"\nlane = 0\ns_m = -10\nbehaviour = { kind = "idm" }\n'
    w = World.from_scenario(write(tmp_path, ok), 0)
    assert sorted(round(a.s_m) for a in w.instance.agents)[0] == -10
    for _ in range(120):
        w.step(0.0, 0.0)
    a = next(t for t in w.agents if t.name == "a")
    assert a.s_m < w.road.length_m  # the oncoming car is on the map after 6 s
