"""Obstacle prediction (paper eq. 4): the objects in route coordinates and their ellipses.

Pure numpy. Objects are predicted at constant velocity, in the plane or (``prediction =
"road"``) along the route; each prediction is an ellipse that keeps the ego's centre out of
the object's box (:func:`ellipse_axes`), and :func:`clear_of_obstacles` checks a plan
against them (the SMPC's hard bound).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.controller.ocp import FAR_M, OBST_FIELDS
from services.controller.route import RouteGeometry
from shared.messages import EgoState, TrackedObject

SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class Track:
    """An object in route coordinates (arc length, lateral), moving at constant velocity."""

    obj: TrackedObject
    s_m: float
    lat_m: float
    vs_mps: float
    vl_mps: float
    half_length_m: float
    half_width_m: float

    def at(self, t_s: float) -> tuple[float, float]:
        return self.s_m + self.vs_mps * t_s, self.lat_m + self.vl_mps * t_s


def _rows(objects: Sequence[TrackedObject]) -> np.ndarray:
    """``[x, y, vx, vy, cos yaw, sin yaw, length, width]`` per object (libm cos/sin, exact)."""
    return np.array(
        [
            (
                o.x_m,
                o.y_m,
                o.vx_mps,
                o.vy_mps,
                math.cos(o.yaw_rad),
                math.sin(o.yaw_rad),
                o.length_m,
                o.width_m,
            )
            for o in objects
        ]
    )


def route_tracks(
    geom: RouteGeometry,
    objects: Sequence[TrackedObject],
    projected: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[Track]:
    """Every object in route coordinates (projected in one vectorised pass).

    ``projected``: the objects' (arc lengths, laterals) if the caller already projected them
    (the SMPC projects the ego and the objects in one pass; each numpy call costs us).
    """
    if not objects:
        return []
    a = _rows(objects)
    s, lat = geom.project_many(a[:, 0:2]) if projected is None else projected
    t = geom.tangent(s)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    vs = a[:, 2] * t[:, 0] + a[:, 3] * t[:, 1]
    vl = a[:, 2] * n[:, 0] + a[:, 3] * n[:, 1]
    # extent along the route of the object's box (it may be crossing)
    c, sn = a[:, 4], a[:, 5]
    length, width = a[:, 6], a[:, 7]
    hl = 0.5 * (
        length * np.abs(c * t[:, 0] + sn * t[:, 1]) + width * np.abs(-sn * t[:, 0] + c * t[:, 1])
    )
    hw = 0.5 * (
        length * np.abs(c * n[:, 0] + sn * n[:, 1]) + width * np.abs(-sn * n[:, 0] + c * n[:, 1])
    )
    return [
        Track(o, float(s[i]), float(lat[i]), float(vs[i]), float(vl[i]), float(hl[i]), float(hw[i]))
        for i, o in enumerate(objects)
    ]


def turned_extents(
    half_length_m: float, half_width_m: float, delta_rad: np.ndarray, margin_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """Half extents (along, across) of the bounding box of the ego's box seen from an object
    whose heading differs by ``delta_rad``, over every difference within ``margin_rad`` of it.

    A box is symmetric, so the difference folds into [0, pi/2]; there both extents
    (``l cos d + w sin d`` and ``l sin d + w cos d``) are concave in ``d``, so the maximum over
    the interval is the unconstrained maximiser clipped into it.
    """
    d = np.abs(np.arctan2(np.sin(delta_rad), np.cos(delta_rad)))
    d = np.where(d > 0.5 * math.pi, math.pi - d, d)
    lo = np.maximum(d - margin_rad, 0.0)
    hi = np.minimum(d + margin_rad, 0.5 * math.pi)
    hl, hw = half_length_m, half_width_m
    da = np.clip(math.atan2(hw, hl), lo, hi)
    db = np.clip(math.atan2(hl, hw), lo, hi)
    return hl * np.cos(da) + hw * np.sin(da), hl * np.sin(db) + hw * np.cos(db)


def ellipse_axes(
    length_m: float | np.ndarray,
    width_m: float | np.ndarray,
    ego_half_length_m: float,
    ego_half_width_m: float,
    delta_rad: np.ndarray,
    margin_rad: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Semi-axes (along, across the object) of the ellipse that keeps the ego's centre out of
    an object's box: sqrt(2) x (its half extents plus the ego's, :func:`turned_extents`)."""
    ea, eb = turned_extents(ego_half_length_m, ego_half_width_m, delta_rad, margin_rad)
    return SQRT2 * (0.5 * length_m + ea), SQRT2 * (0.5 * width_m + eb)


ROAD_PREDICTION_MAX_LAT_M = 10.0  # farther from the route, an object keeps a straight line


def predict_obstacles(
    ego: EgoState,
    objects: Sequence[TrackedObject],
    n: int,
    horizon: int,
    dt_s: float,
    heading_margin_rad: float = 0.0,
    road: tuple[RouteGeometry, Sequence[Track]] | None = None,
) -> np.ndarray:
    """(T+1, n, 6) constant-velocity predictions of the ``n`` nearest objects, padded far away.

    Each row is ``[x, y, cos yaw, sin yaw, a, b]``: an ellipse that circumscribes the
    Minkowski sum of the object's box and the ego's box taken at every heading within
    ``heading_margin_rad`` of its current one (:func:`turned_extents`), so outside it the
    boxes do not touch for those headings. (Before 2026-12-22 the ego's box was taken at the
    object's heading, which let a turned ego's corner reach past the flanks: docs/controller.md.)

    With ``road`` (the route and the objects' :class:`Track` s, in ``objects`` order), an
    object within ``ROAD_PREDICTION_MAX_LAT_M`` of the route keeps its velocity in route
    coordinates instead of in the plane: it follows the bends, and turns with them (the
    ``prediction = "road"`` option; a straight line leaves its lane on a tight bend).
    """
    ehl, ehw = 0.5 * ego.length_m, 0.5 * ego.width_m
    order = sorted(
        range(len(objects)),
        key=lambda i: (
            math.hypot(objects[i].x_m - ego.x_m, objects[i].y_m - ego.y_m),
            objects[i].id,
        ),
    )
    nearest = [objects[i] for i in order]
    out = np.empty((horizon + 1, n, OBST_FIELDS))
    j = np.arange(n)
    # padding: far from the ego, a unit circle
    out[:, :, 0] = ego.x_m + FAR_M * (1 + j)
    out[:, :, 1] = ego.y_m + FAR_M
    out[:, :, 2:6] = [1.0, 0.0, 1.0, 1.0]
    m = min(n, len(nearest))
    if m:
        a = _rows(nearest[:m])
        t = (np.arange(horizon + 1) * dt_s)[:, None]
        out[:, :m, 0] = a[:, 0] + a[:, 2] * t
        out[:, :m, 1] = a[:, 1] + a[:, 3] * t
        out[:, :m, 2] = a[:, 4]
        out[:, :m, 3] = a[:, 5]
        if road is not None:
            _along_road(out, road[0], [road[1][i] for i in order[:m]], a, t)
        delta = ego.yaw_rad - np.arctan2(out[:, :m, 3], out[:, :m, 2])
        out[:, :m, 4], out[:, :m, 5] = ellipse_axes(
            a[:, 6], a[:, 7], ehl, ehw, delta, heading_margin_rad
        )
    return out


def _along_road(
    out: np.ndarray, geom: RouteGeometry, tracks: list[Track], a: np.ndarray, t: np.ndarray
) -> None:
    """Overwrite the straight-line rows of the objects near the route with their motion in
    route coordinates (s + vs t, lat + vl t), heading turned with the route; row 0, where
    they are now, stays exactly as measured."""
    s0 = np.array([tr.s_m for tr in tracks])
    lat0 = np.array([tr.lat_m for tr in tracks])
    near = np.abs(lat0) <= ROAD_PREDICTION_MAX_LAT_M
    if not near.any():
        return
    k = np.nonzero(near)[0]
    vs = np.array([tracks[i].vs_mps for i in k])
    vl = np.array([tracks[i].vl_mps for i in k])
    s_t = s0[k] + vs * t[1:]  # (T, K)
    l_t = lat0[k] + vl * t[1:]
    flat = s_t.ravel()
    centre, normal = geom.centre_normal(flat)
    tan = np.stack([normal[:, 1], -normal[:, 0]], axis=1)  # (normal = tangent turned left)
    xy = centre + normal * l_t.ravel()[:, None]
    shape = s_t.shape
    out[1:, k, 0] = xy[:, 0].reshape(shape)
    out[1:, k, 1] = xy[:, 1].reshape(shape)
    # the object's heading relative to the route where it is now, kept along the route
    t0 = geom.tangent(s0[k])
    rel = np.arctan2(a[k, 5], a[k, 4]) - np.arctan2(t0[:, 1], t0[:, 0])
    yaw = np.arctan2(tan[:, 1], tan[:, 0]).reshape(shape) + rel
    out[1:, k, 2] = np.cos(yaw)
    out[1:, k, 3] = np.sin(yaw)


def clear_of_obstacles(xy: np.ndarray, obstacles: np.ndarray) -> bool:
    """Whether the positions ``xy[k]`` (k = 1.., at the prediction grid's times) stay outside
    every predicted ellipse of :func:`predict_obstacles` (the SMPC's hard bound: outside it
    the boxes do not touch). Row 0, the ego as it is now, is not judged: nothing can move it."""
    k = min(len(xy), len(obstacles))
    if k < 2:
        return True
    o = obstacles[1:k]
    d = xy[1:k, None, :] - o[..., 0:2]
    lx = o[..., 2] * d[..., 0] + o[..., 3] * d[..., 1]
    ly = -o[..., 3] * d[..., 0] + o[..., 2] * d[..., 1]
    return bool(np.all((lx / o[..., 4]) ** 2 + (ly / o[..., 5]) ** 2 >= 1.0))
