"""The world's fast paths give the same floats as the plain vectorised forms they replace.

Each fast path is compared with a reference written the straightforward way (the code it
replaced): bit for bit, not approximately, because seeded runs must reproduce exactly.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.world import metrics as mx
from services.world.autopilot import PurePursuit
from services.world.geometry import box_corners
from services.world.perception import visibility
from services.world.sim import World
from tests.world.helpers import make_world

coord = st.floats(-40.0, 40.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
size = st.floats(0.3, 5.0, allow_nan=False)
speed = st.floats(-8.0, 8.0, allow_nan=False)


def bits(v: float) -> bytes:
    return np.float64(v).tobytes()


@st.composite
def box_pairs(draw):
    ego = mx.Box(draw(coord), draw(coord), draw(angle), draw(size), draw(size))
    ego = mx.Box(ego.x_m, ego.y_m, ego.yaw_rad, ego.length_m, ego.width_m, draw(speed), draw(speed))
    kind = draw(st.sampled_from(["free", "same_velocity", "aligned", "touching", "close"]))
    yaw = ego.yaw_rad if kind in ("aligned", "touching") else draw(angle)
    length, width = draw(size), draw(size)
    if kind == "touching":  # exactly face to face along the ego's heading
        gap = (ego.length_m + length) / 2
        x = ego.x_m + gap * math.cos(ego.yaw_rad)
        y = ego.y_m + gap * math.sin(ego.yaw_rad)
    elif kind == "close":
        x = ego.x_m + draw(st.floats(-4.0, 4.0))
        y = ego.y_m + draw(st.floats(-4.0, 4.0))
    else:
        x, y = draw(coord), draw(coord)
    if kind == "same_velocity":
        vx, vy = ego.vx_mps, ego.vy_mps
    else:
        vx, vy = draw(speed), draw(speed)
    return ego, np.array([x, y, yaw, length, width, vx, vy])


@settings(max_examples=400, deadline=None)
@given(box_pairs())
def test_pair_geometry_row_is_bit_identical(pair):
    ego, a = pair
    clr, ttc = mx.pair_geometry(ego, a[None, :])
    r_clr, r_ttc = mx.pair_geometry_row(
        ego, a[0], a[1], float(np.cos(a[2])), float(np.sin(a[2])), a[3], a[4], a[5], a[6]
    )
    assert bits(r_clr) == bits(clr[0])
    assert bits(r_ttc) == bits(ttc[0])


def test_pair_geometry_row_covers_finite_ttc_and_overlap():
    """The cases that matter most, by construction: a closing head-on pair and an overlap."""
    ego = mx.Box(0.0, 0.0, 0.0, 1.6, 0.9, 3.0, 0.0)
    for a in (
        np.array([12.0, 0.1, math.pi, 4.5, 1.8, -4.0, 0.0]),
        np.array([1.0, 0.2, 0.3, 2, 1, 0, 0]),
    ):
        clr, ttc = mx.pair_geometry(ego, a[None, :])
        got = mx.pair_geometry_row(
            ego, a[0], a[1], float(np.cos(a[2])), float(np.sin(a[2])), a[3], a[4], a[5], a[6]
        )
        assert (bits(got[0]), bits(got[1])) == (bits(clr[0]), bits(ttc[0]))
    assert math.isfinite(got[1]) and got[0] <= 0.0


def reference_log(world: World) -> tuple[float | None, float, list[int]]:
    """TTC, clearance and overlap of the current tick the plain way: the exact test on every
    agent that the circle bound lets near (what the prefilter must reproduce)."""
    e = world._st.ego
    ego = world.ego_box()
    arr = world.agent_array()
    dx, dy = arr[:, 0] - e.x_m, arr[:, 1] - e.y_m
    bound = np.hypot(dx, dy) - world._radius - world._ego_radius
    vrel = np.hypot(arr[:, 5] - ego.vx_mps, arr[:, 6] - ego.vy_mps)
    near = np.flatnonzero(bound <= vrel * mx.TTC_HORIZON_S + 0.5)
    clearance, best, overlap = bound, math.inf, []
    if len(near):
        clr, ttc = mx.pair_geometry(ego, arr[near])
        clearance = bound.copy()
        clearance[near] = clr
        c, s = math.cos(e.yaw_rad), math.sin(e.yaw_rad)
        lon = dx[near] * c + dy[near] * s
        ahead = lon < 0.0 if e.speed_mps < 0.0 else lon > 0.0  # in the direction of travel
        ttc = np.where(ahead | (clr <= 0), ttc, np.inf)
        best = float(ttc.min())
        overlap = near[clr <= 0.0].tolist()
    return (best if math.isfinite(best) else None), max(float(clearance.min()), 0.0), overlap


def check_ticks(world: World, driver: PurePursuit, ticks: int) -> int:
    finite = 0
    for _ in range(ticks):
        ttc, dist, overlap = reference_log(world)
        st_ = world._st
        assert st_.ttc[-1] == ttc and (ttc is None or bits(st_.ttc[-1]) == bits(ttc))
        assert bits(st_.min_dist[-1]) == bits(dist)
        assert world._overlap.tolist() == overlap
        finite += ttc is not None
        if world.done:
            break
        world.step(*driver.command(world.ego_state()))
    return finite


def test_prefilter_matches_the_exact_pass_on_shipped_scenarios():
    finite = 0
    for name, speed_mps in (("logistics-hard", 4.5), ("highway-brake", 5.0)):
        world = World.from_scenario(name, 1)
        finite += check_ticks(world, PurePursuit(world.route(), speed_mps), 400)
    assert finite > 50  # the TTC actually had to be found, not only skipped


agent = st.fixed_dictionaries(
    {
        "cls": st.sampled_from(["car", "two_wheeler", "pedestrian", "unknown"]),
        "lane": st.integers(0, 2),
        "s_m": st.floats(8.0, 40.0),
        "speed_mps": st.floats(0.0, 3.0),
        "behaviour": st.sampled_from([{"kind": "idm"}, {"kind": "static"}]),
    }
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
@given(st.lists(agent, min_size=1, max_size=8), st.floats(2.0, 6.0), st.floats(-0.3, 0.3))
def test_prefilter_never_skips_a_deciding_agent(agents, speed_mps, steer_rad):
    """Random traffic around the ego (some ahead, some oncoming, some overlapping at start)."""
    specs = [{"name": f"a{k}", **a} for k, a in enumerate(agents)]
    world = make_world(specs, ego={"speed_mps": speed_mps})

    class Fixed(PurePursuit):
        def command(self, ego):
            return speed_mps, steer_rad if world.tick < 10 else 0.0

    check_ticks(world, Fixed(world.route(), speed_mps), 80)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
@given(st.lists(agent, min_size=1, max_size=6), st.floats(5.5, 6.5), st.floats(0.6, 1.0))
def test_prefilter_matches_while_reversing(agents, behind_m, reverse_mps):
    """The ego, at rest, backs up towards a static box behind it: the TTC looks behind."""
    specs = [{"name": f"a{k}", **a} for k, a in enumerate(agents)]
    specs.append(
        {
            "name": "behind",
            "cls": "car",
            "lane": 0,
            "s_m": 20.0 - behind_m,
            "speed_mps": 0.0,
            "behaviour": {"kind": "static"},
        }
    )
    world = make_world(specs, ego={"start_s_m": 20.0, "speed_mps": 0.0})

    class Reverse(PurePursuit):
        def command(self, ego):
            return -reverse_mps, 0.0

    check_ticks(world, Reverse(world.route(), 0.0), 100)
    st_ = world._st
    # the box behind was seen while reversing (not only an overlap at the start, which
    # counts in either direction)
    assert any(t is not None and v < 0.0 for t, v in zip(st_.ttc, st_.speeds, strict=True))


def reference_visibility(sx, sy, x, y, yaw, length, width, rays=7):
    """The straightforward occlusion test (all pairs, corners from box_corners)."""
    corners = box_corners(x, y, yaw, length, width)
    centre_ang = np.arctan2(y - sy, x - sx)
    ca = np.arctan2(corners[..., 1] - sy, corners[..., 0] - sx) - centre_ang[:, None]
    ca = (ca + np.pi) % (2 * np.pi) - np.pi
    lo, hi = ca.min(axis=1), ca.max(axis=1)
    dist = np.hypot(x - sx, y - sy)
    frac = (np.arange(rays) + 0.5) / rays
    ray_ang = centre_ang[:, None] + lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    rx, ry = np.cos(ray_ang), np.sin(ray_ang)
    lx, ly = np.cos(centre_ang + lo), np.sin(centre_ang + lo)
    hx, hy = np.cos(centre_ang + hi), np.sin(centre_ang + hi)
    rx3, ry3 = rx[:, :, None], ry[:, :, None]
    inside = ((lx * ry3 - ly * rx3) >= 0) & ((rx3 * hy - ry3 * hx) >= 0)
    nearer = dist[None, :] < dist[:, None] - 0.05
    np.fill_diagonal(nearer, False)
    blocked = (inside & nearer[:, None, :]).any(axis=2)
    return 1.0 - blocked.mean(axis=1)


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 25), st.integers(0, 2**32 - 1), st.sampled_from([7, 5]))
def test_visibility_is_bit_identical_to_the_plain_form(n, seed, rays):
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-30, 30, n), rng.uniform(-10, 10, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    length, width = rng.uniform(0.4, 5.0, n), rng.uniform(0.4, 2.0, n)
    args = (0.3, -0.2, x, y, yaw, length, width, rays)
    want = reference_visibility(*args)
    assert visibility(*args).tobytes() == want.tobytes()
    dist = np.hypot(x - 0.3, y + 0.2)
    assert visibility(*args, dist=dist).tobytes() == want.tobytes()


def reference_to_sd(road, x, y, hint_s=None):
    """The array form of RoadMap.to_sd that the float version replaced."""
    xy = road.ref_xy
    if hint_s is None:
        lo, hi = 0, len(xy) - 1
    else:
        k = int(np.searchsorted(road.ref_s, hint_s))
        lo, hi = max(0, k - 8), min(len(xy) - 1, k + 8)
    seg = xy[lo : hi + 1]
    dx, dy = x - seg[:, 0], y - seg[:, 1]
    k = lo + int(np.argmin(dx * dx + dy * dy))
    k0 = min(k, len(xy) - 2)
    if k > 0:
        px, py = x - xy[k, 0], y - xy[k, 1]
        if px * road._hx[k] + py * road._hy[k] < 0:
            k0 = k - 1
    hx, hy = road._hx[k0], road._hy[k0]
    px, py = x - xy[k0, 0], y - xy[k0, 1]
    along = px * hx + py * hy
    lat = -px * hy + py * hx
    return float(road.ref_s[k0] + along), float(lat), float(road.ref_heading[k0])


@functools.cache
def bent_road():
    return World.from_scenario("keyframes", 1).road  # the bent urban-like map


@settings(max_examples=200, deadline=None)
@given(st.floats(-5.0, 160.0), st.floats(-8.0, 8.0), st.booleans(), st.floats(-3.0, 3.0))
def test_to_sd_is_bit_identical_to_the_array_form(s_m, d_m, hinted, hint_err):
    road = bent_road()
    x, y, _ = road.to_xy(np.array([s_m]), np.array([d_m]))
    hint = s_m + hint_err if hinted else None
    got = road.to_sd(float(x[0]), float(y[0]), hint)
    want = reference_to_sd(road, float(x[0]), float(y[0]), hint)
    assert [bits(v) for v in got] == [bits(v) for v in want]


def reference_idm(v, v0, gap, v_lead, T=1.5, s0=2.0, a=1.5, b=2.0, delta=4.0):
    """IDM written with max(), as before the conditional-expression form."""
    free = 1.0 - (v / v0) ** delta if v0 > 0 else -1.0
    if math.isinf(gap):
        return a * free
    s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b)))
    return max(a * (free - (s_star / max(gap, 0.01)) ** 2), -9.0)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(0.0, 10.0),
    st.sampled_from([0.0, 0.5, 4.0]) | st.floats(0.1, 8.0),
    st.sampled_from([math.inf, 0.0, 0.01, -1.0]) | st.floats(-2.0, 60.0),
    st.floats(-3.0, 10.0),
    st.floats(0.5, 2.5),
    st.floats(0.5, 3.0),
)
def test_idm_is_bit_identical_to_the_max_form(v, v0, gap, v_lead, T, s0):
    from services.world.behaviours import idm_accel

    assert bits(idm_accel(v, v0, gap, v_lead, T, s0)) == bits(
        reference_idm(v, v0, gap, v_lead, T, s0)
    )


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 30), st.integers(0, 2**32 - 1), st.sampled_from([7, 5]), st.floats(1.0, 80.0))
def test_confidence_in_range_is_bit_identical(n, seed, rays, range_m):
    from services.world.perception import (
        KNOWN_CONF,
        UNKNOWN_CONF,
        confidence,
        confidence_in_range,
    )

    rng = np.random.default_rng(seed)
    unknown = rng.random(n) < 0.3
    dist = rng.uniform(0.0, range_m, n)
    dist[0] = range_m  # the edge of the range
    visible = 1.0 - rng.integers(0, rays + 1, n) / rays
    base = np.where(unknown, UNKNOWN_CONF, KNOWN_CONF)
    want = confidence(unknown, dist, visible, range_m)
    assert confidence_in_range(base, dist, visible, range_m).tobytes() == want.tobytes()
