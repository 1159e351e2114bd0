"""Scenario files (TOML or YAML), validated with pydantic, and their per-seed instantiation.

A file describes the map, the ego route, the agents with their behaviours and triggers, and
randomised ranges (``[lo, hi]`` anywhere a number is allowed). ``load_scenario`` validates;
``instantiate`` draws every random value from one seeded generator, in file order, so the same
(scenario, seed) always builds the same world. docs/scenarios.md documents every field.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from services.world.behaviours import (
    Behaviour,
    BehaviourConfig,
    Range,
    Strict,
    behaviour_config,
    build_behaviour,
    check_nonneg_range,
    check_positive_range,
    check_range,
    range_high,
    range_low,
    sample,
)
from services.world.dynamics import EgoLimits
from services.world.road import Crosswalk, Lane, RoadMap, Sidewalk, make_reference
from shared.messages import ObjectClass

SCENARIO_DIR = Path(__file__).parent / "scenarios"
SUFFIXES = (".toml", ".yaml", ".yml")
MAX_COUNT = 1000  # agents per spec: far above any road's worth, far below a frozen machine


class ScenarioError(ValueError):
    """A scenario file is missing or invalid; the message names the file and the field."""


class MapSpec(Strict):
    kind: Literal["urban", "highway"]
    length_m: Range = 150.0
    lane_width_m: Range = 3.5
    lanes_forward: int = Field(1, ge=1, le=4)
    lanes_backward: int = Field(1, ge=0, le=4)
    median_m: float = Field(0.0, ge=0.0)
    sidewalks: bool | None = Field(None, description="default: urban yes, highway no")
    sidewalk_width_m: Range = 2.5
    shoulder_m: float = Field(0.3, ge=0.0)
    bend_deg: Range = 0.0
    crosswalks_s_m: list[Range] = Field(default_factory=list)
    crosswalk_width_m: float = Field(3.0, gt=0.0)
    traffic_speed_limit_mps: float = Field(6.0, gt=0.0)
    segment_m: float = Field(20.0, gt=1.0)

    _v = field_validator("bend_deg", mode="before")(check_range)
    _pos = field_validator("length_m", "lane_width_m", "sidewalk_width_m", mode="after")(
        check_positive_range
    )

    @property
    def has_sidewalks(self) -> bool:
        return self.sidewalks if self.sidewalks is not None else self.kind == "urban"

    @field_validator("crosswalks_s_m", mode="before")
    @classmethod
    def _cw(cls, v: Any) -> Any:
        for r in v or []:
            check_nonneg_range(r)
        return v


class EgoSpec(Strict):
    lane: int = Field(0, ge=0)
    start_s_m: Range = 5.0
    route_length_m: Range = 110.0
    goal_lane: int | None = None
    speed_mps: Range = 0.0
    speed_limit_mps: float = Field(4.5, gt=0.0)
    limits: EgoLimits = Field(default_factory=EgoLimits)

    _v = field_validator("start_s_m", "speed_mps", mode="after")(check_nonneg_range)
    _pos = field_validator("route_length_m", mode="after")(check_positive_range)


class AgentSpec(Strict):
    name: str = Field(min_length=1)
    cls: ObjectClass
    lane: int | None = Field(None, ge=0)
    sidewalk: Literal["left", "right"] | None = None
    s_m: Range | None = None
    s_from_ego_m: Range | None = None
    offset_m: Range = 0.0
    speed_mps: Range = 0.0
    count: int | tuple[int, int] = 1
    spacing_m: Range = 10.0
    probability: float = Field(1.0, ge=0.0, le=1.0)
    length_m: Range | None = None
    width_m: Range | None = None
    height_m: Range | None = None
    behaviour: BehaviourConfig

    # signed: an agent may start behind the map's start and drive in
    _v = field_validator("s_m", "s_from_ego_m", "offset_m", mode="before")(check_range)
    _nonneg = field_validator("speed_mps", "spacing_m", mode="after")(check_nonneg_range)
    _pos = field_validator("length_m", "width_m", "height_m", mode="after")(check_positive_range)

    @field_validator("behaviour", mode="before")
    @classmethod
    def _behaviour(cls, v: Any) -> BehaviourConfig:
        if isinstance(v, BehaviourConfig):
            return v
        return behaviour_config(v)

    @field_validator("count", mode="before")
    @classmethod
    def _count(cls, v: Any) -> Any:
        shape = "count is an integer or an integer range [lo, hi], 0 <= lo <= hi"
        bounds = list(v) if isinstance(v, list | tuple) else [v]
        if len(bounds) != (2 if isinstance(v, list | tuple) else 1) or not all(
            isinstance(b, int) and not isinstance(b, bool) for b in bounds
        ):
            raise ValueError(shape)
        if bounds[0] < 0 or bounds[0] > bounds[-1]:
            raise ValueError(shape)
        if bounds[-1] > MAX_COUNT:
            raise ValueError(
                f"count at most {MAX_COUNT}: each one is an agent the world steps every tick"
            )
        return v

    @model_validator(mode="after")
    def _place(self) -> AgentSpec:
        if (self.lane is None) == (self.sidewalk is None):
            raise ValueError("give exactly one of 'lane' (index) or 'sidewalk' (left/right)")
        if (self.s_m is None) == (self.s_from_ego_m is None):
            raise ValueError("give exactly one of 's_m' or 's_from_ego_m'")
        return self


class Layout(Strict):
    """One concrete situation: map, ego and agents (a scenario has one or several)."""

    name: str = "main"
    weight: float = Field(1.0, gt=0.0)
    map: MapSpec
    ego: EgoSpec = Field(default_factory=EgoSpec)
    agents: list[AgentSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _indices(self) -> Layout:
        """Every check across fields at once, so a file with several such mistakes shows
        them all in one error instead of one per run."""
        if problems := self._problems():
            raise ValueError("; ".join(problems))
        return self

    def _problems(self) -> list[str]:
        out = []
        n = self.map.lanes_forward + self.map.lanes_backward
        fwd = f"a forward lane (0..{self.map.lanes_forward - 1})"
        if self.ego.lane >= self.map.lanes_forward:
            out.append(f"ego.lane {self.ego.lane} must be {fwd}")
        if self.ego.goal_lane is not None and not 0 <= self.ego.goal_lane < self.map.lanes_forward:
            out.append(f"ego.goal_lane {self.ego.goal_lane} must be {fwd}")
        shortest = range_low(self.map.length_m)
        if range_high(self.ego.start_s_m) + 2.0 > shortest:
            out.append(
                f"ego.start_s_m {self.ego.start_s_m} must end at least 2 m before the end of the "
                f"map (map.length_m {self.map.length_m})"
            )
        for k, a in enumerate(self.agents):
            if a.lane is not None and a.lane >= n:
                out.append(f"agents[{k}] ({a.name}).lane {a.lane} >= number of lanes {n}")
            if a.sidewalk is not None and not self.map.has_sidewalks:
                out.append(f"agents[{k}] ({a.name}) is on a sidewalk but the map has none")
            # agents may start behind the map's start, or an oncoming one beyond its end, and
            # drive in; one that travels forwards from beyond the end in every draw never does
            oncoming = (a.lane is not None and a.lane >= self.map.lanes_forward) or (
                a.sidewalk is not None and getattr(a.behaviour, "direction", 1) < 0
            )
            nearest, _ = self._s_span(a)
            if getattr(a.behaviour, "kind", "") == "crosswalk_cross":
                out += self._crosswalk_problems(k, a)
            if not oncoming and nearest >= range_high(self.map.length_m):
                field = "s_m" if a.s_m is not None else "s_from_ego_m"
                out.append(
                    f"agents[{k}] ({a.name}).{field} {getattr(a, field)} puts it beyond the end "
                    f"of the map (map.length_m {self.map.length_m}) in every draw, travelling "
                    "away from it"
                )
        return out

    def _s_span(self, a: AgentSpec) -> tuple[float, float]:
        """The lowest and highest s an agent can be drawn at (``s_from_ego_m`` counts from
        the ego's start)."""
        if a.s_m is not None:
            return range_low(a.s_m), range_high(a.s_m)
        rel, start = a.s_from_ego_m or 0.0, self.ego.start_s_m
        return range_low(start) + range_low(rel), range_high(start) + range_high(rel)

    def _crosswalk_problems(self, k: int, a: AgentSpec) -> list[str]:
        """A crosswalk crossing needs a crosswalk its position range can meet (the two are
        drawn independently, so a range that never meets one is a mistake in the file)."""
        if not self.map.crosswalks_s_m:
            return [
                f"agents[{k}] ({a.name}) crosses at a crosswalk but map.crosswalks_s_m is empty"
            ]
        half = self.map.crosswalk_width_m / 2
        lo, hi = self._s_span(a)
        if a.s_m is not None:
            field, value = "s_m", a.s_m
        else:
            at = f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}"
            field = "s_from_ego_m"
            value = f"{a.s_from_ego_m} (s {at} with ego.start_s_m {self.ego.start_s_m})"
        if not any(
            lo <= range_high(c) + half and range_low(c) - half <= hi
            for c in self.map.crosswalks_s_m
        ):
            return [
                f"agents[{k}] ({a.name}).{field} {value} never meets a crosswalk "
                f"(map.crosswalks_s_m {self.map.crosswalks_s_m})"
            ]
        return []


class Scenario(Strict):
    name: str
    version: int = Field(1, ge=1)
    description: str = ""
    time_limit_s: float = Field(90.0, gt=0.0)
    stagnation_s: float = Field(20.0, gt=0.0)
    perception_range_m: float = Field(40.0, gt=0.0)
    map: MapSpec | None = None
    ego: EgoSpec | None = None
    agents: list[AgentSpec] = Field(default_factory=list)
    variants: list[Layout] = Field(default_factory=list)
    source: str = ""

    @model_validator(mode="after")
    def _one_form(self) -> Scenario:
        if self.variants and self.map is not None:
            raise ValueError("give either top-level map/ego/agents or a 'variants' list, not both")
        if not self.variants and self.map is None:
            raise ValueError("missing 'map' (or a 'variants' list)")
        if self.map is not None:
            Layout(map=self.map, ego=self.ego or EgoSpec(), agents=self.agents)
        return self

    @property
    def layouts(self) -> list[Layout]:
        if self.variants:
            return self.variants
        return [Layout(map=self.map, ego=self.ego or EgoSpec(), agents=self.agents)]


# --- loading ---------------------------------------------------------------------------------
def list_scenarios() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.iterdir() if p.suffix in SUFFIXES)


def _shipped(name: str) -> Path | None:
    for suf in SUFFIXES:
        cand = SCENARIO_DIR / f"{name}{suf}"
        if cand.exists():
            return cand
    return None


def _resolve(name_or_path: str | Path) -> Path:
    """A bare shipped name wins over a stray local file of that name (``./NAME`` is the
    file); anything else that exists and is not a folder is a file, or a pipe (/dev/stdin)."""
    p = Path(name_or_path)
    raw = str(name_or_path)
    bare = "/" not in raw and p.suffix not in SUFFIXES
    if bare and (shipped := _shipped(raw)) is not None:
        return shipped
    if p.exists() and not p.is_dir():
        return p
    if p.suffix not in SUFFIXES:  # ./my-scenario for ./my-scenario.toml
        for suffix in SUFFIXES:
            if (q := Path(raw + suffix)).is_file():
                return q
    if not bare:  # meant as a path (a folder of that name is not one)
        what = "is a folder, not a scenario file" if p.is_dir() else "scenario file not found"
        tried = "" if p.suffix in SUFFIXES else f" (nor with {', '.join(SUFFIXES)})"
        raise ScenarioError(f"{raw}: {what}{tried}")
    raise ScenarioError(
        f"unknown scenario {raw!r}; known: {list_scenarios()} (or give a file path)"
    )


# pydantic reports a value that fits no member of a union once per member, with the
# member's type tag (``float``, ``str-enum[EventKind]``) in the location
_RANGE_TAGS = ("float", "tuple[float, float]")


def _is_tag(part: Any) -> bool:
    return isinstance(part, str) and (part in _RANGE_TAGS or "[" in part)


def _union_field(loc: tuple[Any, ...]) -> tuple[tuple[Any, ...], Any] | None:
    """(the field's location, the member's tag) when ``loc`` points into a union member."""
    for i, part in enumerate(loc):
        if _is_tag(part):
            return loc[:i], part
    return None


def _expected_items(text: str) -> list[str]:
    """``"'a', 'b' or 'c'"`` -> ``["'a'", "'b'", "'c'"]`` (pydantic's ``expected``)."""
    return [x for part in text.split(", ") for x in part.split(" or ") if x]


def _merged(errors: list[dict[str, Any]], tags: set[Any]) -> str:
    """One message for a value that fits no member of a union."""
    if tags <= set(_RANGE_TAGS):
        return "expected a finite number or a [lo, hi] pair of finite numbers"
    expected = [e.get("ctx", {}).get("expected") for e in errors]
    if all(isinstance(x, str) for x in expected):
        items = [i for x in expected for i in _expected_items(x)]
        return "Input should be " + (
            items[0] if len(items) == 1 else ", ".join(items[:-1]) + " or " + items[-1]
        )
    return "; or ".join(dict.fromkeys(e["msg"] for e in errors))


def _fmt_errors(path: Path, exc: ValidationError) -> str:
    # first pass: the errors of one union field are merged into its first one's place
    order: list[tuple[tuple[Any, ...], dict[str, Any], bool]] = []  # (loc, error, a union's)
    unions: dict[tuple[Any, ...], tuple[list[dict[str, Any]], set[Any]]] = {}
    for e in exc.errors():
        loc_t = tuple(e["loc"])
        hit = _union_field(loc_t) if e["type"] != "extra_forbidden" else None
        if hit is None:
            order.append((loc_t, e, False))
            continue
        field, tag = hit
        if field not in unions:
            unions[field] = ([], set())
            order.append((field, e, True))
        unions[field][0].append(e)
        unions[field][1].add(tag)
    lines: list[str] = []
    for loc_t, e, is_union in order:
        msg = _merged(*unions[loc_t]) if is_union else e["msg"]
        loc = ".".join(str(x) for x in loc_t)
        where = f"field '{loc}'" if loc else "scenario"
        got = e.get("input")
        if isinstance(got, dict):  # a check across fields: its message names them
            lines.append(f"  {where}: {msg}")
            continue
        got_s = repr(got)
        if len(got_s) > 60:
            got_s = got_s[:57] + "..."
        lines.append(f"  {where}: {msg} (got {got_s})")
    return "\n".join([f"{path}: invalid scenario ({len(lines)} error(s))", *lines])


def scenario_digest(sc: Scenario) -> str:
    """sha256 (first 16 hex) of a scenario's validated content, not of where it was read:
    benchmarks tell an edited file from the one their stored results came from."""
    blob = json.dumps(sc.model_dump(mode="json", exclude={"source"}), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario by shipped name or file path (raises ScenarioError)."""
    path = _resolve(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return parse_scenario(text, path)


_AS_YAML = " (a file not named .toml is read as YAML, or TOML when it is not YAML)"


def _decode(text: str, path: Path) -> tuple[Literal["toml", "yaml"], Any]:
    """(format, decoded text), each format tried once: TOML for a file named .toml;
    otherwise YAML, unless the text is not a YAML table but is a TOML one (a TOML scenario
    on a pipe, ``/dev/stdin``, has no name to tell by). Raises ScenarioError with the
    chosen format's syntax error (a text neither parses as is reported as YAML)."""
    if path.suffix == ".toml":
        try:
            return "toml", tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    try:
        data, error = yaml.safe_load(text), None
    except yaml.YAMLError as exc:
        data, error = None, exc
    if not isinstance(data, dict):
        try:
            return "toml", tomllib.loads(text)  # a TOML document is always a table
        except tomllib.TOMLDecodeError:
            pass
    if error is not None:
        raise ScenarioError(f"{path}: not valid YAML{_AS_YAML}: {error}") from error
    return "yaml", data


def scenario_format(text: str, path: Path) -> Literal["toml", "yaml"]:
    """The format :func:`parse_scenario` reads ``text`` as (``yaml`` for text neither
    format reads)."""
    try:
        return _decode(text, path)[0]
    except ScenarioError:
        return "toml" if path.suffix == ".toml" else "yaml"


def parse_scenario(text: str, path: Path) -> Scenario:
    """Validate a scenario's text; ``path`` names it in errors and, with the text, picks TOML
    or YAML (:func:`scenario_format`; a pipe, read once, is parsed here so that its text can
    be kept)."""
    _, data = _decode(text, path)  # (TOML is always a table)
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: expected a table of fields at the top level{_AS_YAML}")
    data.setdefault("name", path.stem)
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(_fmt_errors(path, exc)) from None
    return sc.model_copy(update={"source": str(path)})


# --- instantiation -----------------------------------------------------------------------------
CLASS_SIZE: dict[ObjectClass, tuple[float, float, float]] = {
    ObjectClass.CAR: (4.3, 1.85, 1.5),
    ObjectClass.TWO_WHEELER: (1.9, 0.8, 1.6),
    ObjectClass.PEDESTRIAN: (0.5, 0.5, 1.75),
    ObjectClass.UNKNOWN: (1.2, 1.0, 0.8),
}
PALETTE_SIZE = 6


@dataclass
class AgentInit:
    name: str
    cls: ObjectClass
    s_m: float
    d_m: float
    speed_mps: float
    direction: int
    length_m: float
    width_m: float
    height_m: float
    colour: int
    yaw_rel_rad: float
    behaviour: Behaviour


@dataclass
class Instance:
    """A scenario drawn for one seed: everything the world needs to start."""

    scenario: Scenario
    layout: Layout
    seed: int
    road: RoadMap
    ego_lane: int
    goal_lane: int
    start_s_m: float
    goal_s_m: float
    ego_speed_mps: float
    agents: list[AgentInit]


def build_map(spec: MapSpec, rng: np.random.Generator, name: str) -> RoadMap:
    length = sample(rng, spec.length_m)
    width = sample(rng, spec.lane_width_m)
    bend = math.radians(sample(rng, spec.bend_deg))
    sw = sample(rng, spec.sidewalk_width_m) if spec.has_sidewalks else None
    cws = sorted(sample(rng, r) for r in spec.crosswalks_s_m)
    s, xy, heading = make_reference(length, bend)
    lanes: list[Lane] = []
    # forward lanes: index 0 is the rightmost; the reference line is the centre of the median
    for k in range(spec.lanes_forward):
        d = -(spec.median_m / 2 + width * (spec.lanes_forward - k - 0.5))
        lanes.append(Lane(k, d, width, +1, spec.traffic_speed_limit_mps))
    for k in range(spec.lanes_backward):
        d = spec.median_m / 2 + width * (k + 0.5)
        lanes.append(Lane(spec.lanes_forward + k, d, width, -1, spec.traffic_speed_limit_mps))
    if spec.lanes_backward == 0:
        # one-way carriageway: centre it on the reference line
        shift = width * spec.lanes_forward / 2
        lanes = [
            Lane(ln.index, ln.d_m + shift, ln.width_m, ln.direction, ln.speed_limit_mps)
            for ln in lanes
        ]
    left = max(ln.left_m for ln in lanes) + spec.shoulder_m
    right = min(ln.right_m for ln in lanes) - spec.shoulder_m
    sidewalks = []
    if sw is not None:
        sidewalks = [Sidewalk("right", right, right - sw), Sidewalk("left", left, left + sw)]
    return RoadMap(
        name=name,
        ref_s=s,
        ref_xy=xy,
        ref_heading=heading,
        lanes=lanes,
        sidewalks=sidewalks,
        crosswalks=[Crosswalk(c, spec.crosswalk_width_m) for c in cws],
        segment_m=spec.segment_m,
        shoulder_m=spec.shoulder_m,
    )


def instantiate(scenario: Scenario, seed: int) -> Instance:
    """Draw one concrete world from ``scenario`` with ``numpy.random.default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    layouts = scenario.layouts
    w = np.array([lay.weight for lay in layouts], dtype=float)
    layout = (
        layouts[int(rng.choice(len(layouts), p=w / w.sum()))] if len(layouts) > 1 else layouts[0]
    )
    road = build_map(layout.map, rng, f"{scenario.name}/{layout.name}")
    ego = layout.ego
    start = sample(rng, ego.start_s_m)
    goal = min(start + sample(rng, ego.route_length_m), road.length_m - 1.0)
    ego_speed = sample(rng, ego.speed_mps)
    agents: list[AgentInit] = []
    for spec in layout.agents:
        present = rng.uniform() < spec.probability
        if isinstance(spec.count, tuple | list):
            count = int(rng.integers(int(spec.count[0]), int(spec.count[1]) + 1))
        else:
            count = int(spec.count)
        if not present:
            count = 0
        base_s = (
            sample(rng, spec.s_m)
            if spec.s_m is not None
            else start + sample(rng, spec.s_from_ego_m)
        )
        along = 0.0  # the distance of member n from the first: the sum of the n spacings
        for n in range(count):
            if spec.lane is not None:
                lane = road.lanes[spec.lane]
                d = lane.d_m + sample(rng, spec.offset_m)
                direction = lane.direction
            else:
                walk = next(w for w in road.sidewalks if w.side == spec.sidewalk)
                d = walk.centre_d_m + sample(rng, spec.offset_m)
                direction = int(getattr(spec.behaviour, "direction", 1))
            step = sample(rng, spec.spacing_m)  # drawn for every member: the stream stays put
            along += step if n > 0 else 0.0
            s0 = base_s + along * direction
            L, W, H = CLASS_SIZE[spec.cls]

            def jitter(r: Range | None, dflt: float) -> float:
                return sample(rng, r) if r is not None else dflt * float(rng.uniform(0.9, 1.1))

            length, width, height = (
                jitter(spec.length_m, L),
                jitter(spec.width_m, W),
                jitter(spec.height_m, H),
            )
            cfg = spec.behaviour
            if n > 0 and cfg.event is None:
                cfg = cfg.model_copy(update={"event": "none"})  # a group records one event
            beh = build_behaviour(cfg, rng)
            yaw_rel = 0.0 if direction > 0 else math.pi
            if spec.cls == ObjectClass.PEDESTRIAN and spec.sidewalk is not None:
                facing_road = -math.pi / 2 if spec.sidewalk == "left" else math.pi / 2
                if sample(rng, getattr(spec.behaviour, "walk_speed_mps", 1.0)) == 0.0:
                    yaw_rel = facing_road
            if spec.cls == ObjectClass.UNKNOWN:
                yaw_rel = float(rng.uniform(-0.6, 0.6))
            agents.append(
                AgentInit(
                    name=spec.name if count == 1 else f"{spec.name}{n}",
                    cls=spec.cls,
                    s_m=s0,
                    d_m=d,
                    speed_mps=sample(rng, spec.speed_mps),
                    direction=direction,
                    length_m=length,
                    width_m=width,
                    height_m=height,
                    colour=int(rng.integers(PALETTE_SIZE)),
                    yaw_rel_rad=yaw_rel,
                    behaviour=beh,
                )
            )
    return Instance(
        scenario=scenario,
        layout=layout,
        seed=seed,
        road=road,
        ego_lane=ego.lane,
        goal_lane=ego.goal_lane if ego.goal_lane is not None else ego.lane,
        start_s_m=start,
        goal_s_m=goal,
        ego_speed_mps=ego_speed,
        agents=agents,
    )
