"""Reference mapping Psi(s, P_nom) (paper eq. 11): the reference path of one solve.

Pure numpy. The reference path is the route centreline bent by the strategy's lateral rule
(in-lane offset, lane change) and timed by its speed rule (speed scaling, gap to the object in
path, stop point before the conflict), with the road corridor widened to hold the ego
(:func:`widen_for_ego`). The objects come in as :class:`~services.controller.prediction.Track`
s; their prediction is in :mod:`services.controller.prediction`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from services.controller.config import PathRule
from services.controller.prediction import Track
from services.controller.route import RouteGeometry
from shared.messages import EgoState

STOP_DEADBAND_M = 0.3  # a stop point this close counts as reached
# The corridor widened to hold an ego at or past its edge (widen_for_ego): a margin at the
# ego for the solver's tolerance, plus where its motion carries it for EDGE_HOLD_S, then a
# bound closing in at EDGE_RETURN_SLOPE m per m travelled (at most EDGE_RETURN_MPS). So no
# plan leads further out than the ego's own motion (a flat 5 cm widening let each tick's
# plan creep outwards, and could not hold an ego heading outwards: that solve failed).
EDGE_MARGIN_M = 0.01
EDGE_ZONE_M = 0.05  # this close to the bound (or past it) the ego's drift is held too
EDGE_HOLD_S = 0.45
EDGE_RETURN_SLOPE = 0.03
EDGE_RETURN_MPS = 0.1


JOIN_TIME_S = 1.5  # a lane change's join is never shorter than this much travel
STANDING_MPS = 1.0  # slower than this along the road, an object blocks a passing lane
LATERAL_RUN = 4.0  # metres of travel per metre of lateral shift when a reference rejoins
MIN_RAMP_M = 1.0  # shortest in-lane shift of a nudge (the steering limits do the rest)


def _smooth(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _smooth_v(x: np.ndarray) -> np.ndarray:
    """:func:`_smooth` elementwise (the same operations, so the same numbers)."""
    x = np.minimum(np.maximum(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _pass_side(
    tracks: Sequence[Track],
    target: Track,
    l_e: float,
    lane_w: float,
    reach_m: float,
    ehw: float,
    rooms: tuple[float, float],
) -> float:
    """+1 (left) or -1 (right) for passing ``target``. ``rooms`` is the room (m) to the left
    and to the right of the route for the ego's centre.

    - A side with room for a lane wins over one without: an ego in the leftmost lane passes
      on the right, instead of squeezing towards the road's edge where no pass fits. With
      neither, the side with more room.
    - With both, a side is blocked when a (nearly) standing object in its lane is beside
      ``target`` (within ``reach_m`` of it along the road). Moving traffic does not block a
      side: the SMPC's predictions wait for it to go by. The free side wins over a blocked
      one, wherever the ego stands: it may have drifted out towards the blocked side before
      the strategy saw the block, or a back-off may have left it there.
    - Otherwise an ego already a tenth of a lane out to one side keeps that side, so the
      choice cannot flip mid-pass; one in the middle goes left.
    """
    room_l, room_r = rooms
    if not (room_l >= lane_w and room_r >= lane_w):  # a lane on one side at most
        return 1.0 if room_l >= room_r else -1.0

    def blocked(side: float) -> bool:
        centre = side * lane_w
        return any(
            tr is not target
            and abs(tr.vs_mps) < STANDING_MPS
            and abs(tr.s_m - target.s_m) < target.half_length_m + tr.half_length_m + reach_m
            and abs(tr.lat_m - centre) < 0.5 * lane_w + tr.half_width_m - ehw
            for tr in tracks
        )

    left_blocked, right_blocked = blocked(1.0), blocked(-1.0)
    if left_blocked != right_blocked:
        return -1.0 if left_blocked else 1.0
    if abs(l_e) > 0.1 * lane_w:
        return 1.0 if l_e > 0 else -1.0
    return 1.0


def _join_v(x: np.ndarray) -> np.ndarray:
    """Weight of the path in a join: linear, so the reference leaves the ego at a bounded
    lateral rate instead of the zero slope of a smoothstep (which lags every solve)."""
    return np.minimum(np.maximum(x, 0.0), 1.0)


def _blend_m(transition_m: float, lateral_m: float) -> float:
    """Length over which a reference joins its path from the ego's lateral position: half a
    transition, and at least ``LATERAL_RUN`` metres of travel per metre of lateral gap, so the
    join's own slope stays at most 1 / LATERAL_RUN."""
    return max(0.5 * transition_m, LATERAL_RUN * lateral_m)


@dataclass
class Reference:
    """The reference of one solve: arc lengths, offsets, speeds and the road corridor."""

    s_m: np.ndarray
    offset_m: np.ndarray
    speed_mps: np.ndarray
    p_ref: np.ndarray
    u_ref: np.ndarray
    centre: np.ndarray
    normal: np.ndarray
    left_m: np.ndarray
    right_m: np.ndarray
    stop_s_m: float | None
    target_id: int | None
    lane_change_allowed: bool | None
    ego_s_m: float
    ego_lat_m: float


def widen_for_ego(
    left: np.ndarray,
    right: np.ndarray,
    l_e: float,
    ego: EgoState,
    normal: np.ndarray,
    dt_s: float,
    accel_mps2: float,
    steer_rate_radps: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The corridor widened, stage by stage, just enough to hold the ego's own motion: its
    position, plus (within ``EDGE_ZONE_M`` of the bound) where its lateral speed and steering
    carry it for ``EDGE_HOLD_S`` at up to full acceleration, then a bound closing in at a
    lateral speed the ego can reach at its speed (none when stopped)."""
    v_e = max(ego.speed_mps, 0.0)
    v_d = v_e + accel_mps2 * EDGE_HOLD_S  # the fastest it can be going within the hold
    # heading relative to the road, plus the turn its steering adds while it is steered back
    # at the rate limit (+ to the left)
    sin_rel = math.cos(ego.yaw_rad) * normal[0] + math.sin(ego.yaw_rad) * normal[1]
    rel = math.asin(max(-1.0, min(1.0, sin_rel)))
    d = ego.steer_rad
    turn = v_d * math.tan(d) * abs(d) / (2.0 * steer_rate_radps * ego.wheelbase_m)
    t_k = dt_s * np.arange(len(left))
    held = np.minimum(t_k, EDGE_HOLD_S)
    drift = v_d * math.sin(rel + turn) * held
    rate = min(EDGE_RETURN_MPS, EDGE_RETURN_SLOPE * v_e)
    closing = EDGE_MARGIN_M - rate * np.maximum(t_k - EDGE_HOLD_S, 0.0)
    # the drift only where the ego is already at the edge: inside, its room is the road's
    at_left, at_right = l_e + EDGE_ZONE_M >= left[0], -l_e + EDGE_ZONE_M >= right[0]
    left = np.maximum(left, l_e + closing + (np.maximum(drift, 0.0) if at_left else 0.0))
    right = np.maximum(right, -l_e + closing + (np.maximum(-drift, 0.0) if at_right else 0.0))
    return left, right


def build_reference(
    geom: RouteGeometry,
    ego: EgoState,
    tracks: Sequence[Track],
    rule: PathRule,
    *,
    horizon: int,
    dt_s: float,
    speed_max_mps: float,
    accel_mps2: float,
    steer_rate_radps: float = 0.8,
    road_margin_m: float = 0.1,
    ego_sl: tuple[float, float] | None = None,
) -> Reference:
    """Psi(s, P_nom): the strategy's reference over the horizon."""
    s_e, l_e = geom.project(ego.x_m, ego.y_m) if ego_sl is None else ego_sl
    v_e = max(ego.speed_mps, 0.0)
    ehl, ehw = 0.5 * ego.length_m, 0.5 * ego.width_m
    lane_w = geom.lane_width_m
    ahead = [tr for tr in tracks if -ehl - tr.half_length_m < tr.s_m - s_e < rule.lookahead_m]
    in_lane = [tr for tr in ahead if abs(tr.lat_m) < 0.5 * lane_w + tr.half_width_m]

    def room_left(s: float) -> float:
        return float(geom.left_m(s)) - ehw - road_margin_m

    def room_right(s: float) -> float:
        return float(geom.right_m(s)) - ehw - road_margin_m

    # --- lateral rule: offset(s, k) -----------------------------------------------------
    target: Track | None = None
    lane_ok: bool | None = None
    # offset_fn(s, k): the lateral offset at arc length s in stage k (numpy arrays, broadcast)
    offset_fn: Callable[[np.ndarray, np.ndarray], np.ndarray]
    if rule.kind == "offset":
        front = [tr for tr in in_lane if tr.s_m + tr.half_length_m > s_e]
        side = {"left": 1.0, "right": -1.0, "away": 0.0}[rule.offset_side]
        if rule.offset_side == "away" and front:  # nothing ahead: nothing to move away from
            near = min(front, key=lambda tr: tr.s_m)
            target = near
            side = -1.0 if near.lat_m > 0.05 else 1.0
        in_lane_room = max(0.5 * lane_w - ehw - road_margin_m, 0.0)
        goal = side * min(rule.lateral_offset_m, in_lane_room)
        # the shift is complete where the obstacle begins: a ramp of fixed length anchored at
        # the ego would recede as the ego creeps closer, and the gap rule would park it there
        ramp_m = rule.transition_m
        if target is not None:
            room_m = target.s_m - target.half_length_m - (s_e + ehl)
            ramp_m = min(ramp_m, max(room_m, MIN_RAMP_M))

        def offset_fn(s: np.ndarray, k: np.ndarray) -> np.ndarray:
            return l_e + (goal - l_e) * _smooth_v((s - s_e) / ramp_m)

    elif rule.kind == "lane_change":
        ext = ehl + rule.pass_clearance_m
        cands = [
            tr
            for tr in in_lane
            if tr.s_m + tr.half_length_m + ext + rule.transition_m > s_e
            and tr.s_m - s_e < rule.lookahead_m
        ]
        target = min(cands, key=lambda tr: tr.s_m) if cands else None
        shift = 0.0
        if target is not None:
            # the room for the ego's centre on either side, where it is and beside the target
            rooms = (
                min(room_left(s_e), room_left(target.s_m)),
                min(room_right(s_e), room_right(target.s_m)),
            )
            side = 1.0
            if rule.pass_side == "either":
                reach_m = ext + rule.transition_m
                side = _pass_side(ahead, target, l_e, lane_w, reach_m, ehw, rooms)
            room = rooms[0] if side > 0 else rooms[1]
            lane_ok = room >= lane_w
            shift = side * (lane_w if lane_ok else max(min(room, lane_w), 0.0))

        blend_m = _blend_m(rule.transition_m, max(abs(shift - l_e), abs(l_e)))
        if target is not None:
            # complete where the target begins, or the gap rule keeps the ego behind it for
            # good (a standstill after `stop`); but never shorter than JOIN_TIME_S of travel
            room_m = target.s_m - target.half_length_m - (s_e + ehl)
            blend_m = min(blend_m, max(room_m, v_e * JOIN_TIME_S, MIN_RAMP_M))

        def offset_fn(s: np.ndarray, k: np.ndarray) -> np.ndarray:
            if target is None:
                planned = np.zeros(np.broadcast(s, k).shape)
            else:
                d = s - (target.s_m + target.vs_mps * (k * dt_s))  # target.at(k dt), along
                start = -(target.half_length_m + ext)
                end = target.half_length_m + ext
                tr_m = rule.transition_m
                w = np.where(
                    d < start,
                    _smooth_v((d - start + tr_m) / tr_m),
                    np.where(d <= end, 1.0, 1.0 - _smooth_v((d - end) / tr_m)),
                )
                planned = shift * w
            # start from where the ego is: a ramp that began behind it (a late decision, or
            # a lagging ego) would otherwise ask for a lateral jump, and the tracking cost
            # answers a jump with a swerve that overshoots the target lane
            return l_e + (planned - l_e) * _join_v((s - s_e) / blend_m)

    else:
        blend_m = _blend_m(rule.transition_m, abs(l_e))

        def offset_fn(s: np.ndarray, k: np.ndarray) -> np.ndarray:
            # back to the centreline from where the ego is (after a nudge or an overtake
            # ends), not with a jump
            return l_e * (1.0 - _join_v((s - s_e) / blend_m)) + np.zeros(np.broadcast(s, k).shape)

    # --- longitudinal rule: limits on the reference arc length per stage ----------------
    gap = rule.gap_m + rule.time_gap_s * v_e
    limits = np.full(horizon + 1, geom.length_m - ehl)
    conflict_s = math.inf
    stages = np.arange(horizon + 1)
    if ahead:
        # every (stage, object) pair at once: rows are stages, columns objects
        cols = [
            (tr.s_m, tr.vs_mps, tr.lat_m, tr.vl_mps, tr.half_length_m, tr.half_width_m)
            for tr in ahead
        ]
        tr_s, tr_vs, tr_l, tr_vl, tr_hl, tr_hw = np.array(cols).T
        t = (stages * dt_s)[:, None]
        s_o = tr_s + tr_vs * t
        l_o = tr_l + tr_vl * t
        band = tr_hw + ehw + rule.band_margin_m
        near = ~((s_o - s_e > rule.lookahead_m) | (s_o + tr_hl < s_e))
        hit = near & (np.abs(l_o - offset_fn(s_o, stages[:, None])) < band)
        if hit.any():
            front_edge = s_o - tr_hl - ehl
            limits = np.minimum(limits, np.where(hit, front_edge - gap, np.inf).min(axis=1))
            conflict_s = min(conflict_s, float(front_edge[hit].min()))
    stop_s: float | None = None
    if rule.kind == "stop":
        if math.isfinite(conflict_s):
            stop_s = conflict_s - rule.stop_standoff_m
        else:
            stop_s = s_e + v_e * v_e / (2.0 * rule.comfort_decel_mps2)
        stop_s = max(stop_s, s_e)
        if stop_s - s_e < STOP_DEADBAND_M:  # close enough: hold here instead of creeping
            stop_s = s_e
        limits = np.minimum(limits, stop_s)

    # --- speed profile -----------------------------------------------------------------
    s_ref = np.empty(horizon + 1)
    v_ref = np.empty(horizon + 1)
    s, v = s_e, v_e
    b = rule.comfort_decel_mps2
    for k in range(horizon + 1):
        s_ref[k] = s
        lim = max(limits[k], s_e) if k == 0 else limits[k]
        v_goal = min(geom.speed_limit_at(s), speed_max_mps) * rule.speed_scale
        v_cap = math.sqrt(2.0 * b * max(lim - s, 0.0))
        v = max(min(v_goal, v + accel_mps2 * dt_s, v_cap), 0.0)
        v_ref[k] = v
        nxt = limits[k + 1] if k < horizon else lim
        s = max(min(s + v * dt_s, nxt), s)

    offset = offset_fn(s_ref, stages)
    left = geom.left_m(s_ref) - ehw - road_margin_m
    right = geom.right_m(s_ref) - ehw - road_margin_m
    offset = np.minimum(np.maximum(offset, -right), left)  # np.clip, without its overhead
    # never make the current position infeasible: widen the corridor to include it, closing
    # in along the horizon so the plan leads back inside instead of further out
    centre, normal = geom.centre_normal(s_ref)
    left, right = widen_for_ego(
        left, right, l_e, ego, normal[0], dt_s, accel_mps2, steer_rate_radps
    )
    p_ref = centre + offset[:, None] * normal
    steer_ref = np.arctan(ego.wheelbase_m * geom.curvature(s_ref))
    u_ref = np.stack([v_ref, steer_ref], axis=1)
    return Reference(
        s_m=s_ref,
        offset_m=offset,
        speed_mps=v_ref,
        p_ref=p_ref,
        u_ref=u_ref,
        centre=centre,
        normal=normal,
        left_m=left,
        right_m=right,
        stop_s_m=stop_s,
        target_id=None if target is None else target.obj.id,
        lane_change_allowed=lane_ok,
        ego_s_m=s_e,
        ego_lat_m=l_e,
    )
