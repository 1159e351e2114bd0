"""Route geometry: arc length, projection and interpolation along the nominal path P_nom."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.messages import MIN_SEGMENT_M, Route


@dataclass(frozen=True)
class RoutePose:
    """The route at one arc length: centre point, unit tangent and left normal, corridor."""

    centre: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    left_m: float
    right_m: float
    speed_limit_mps: float


class RouteGeometry:
    """Piecewise-linear centreline with per-point bounds; beyond the ends it extrapolates."""

    def __init__(self, route: Route) -> None:
        pts = np.array([[p.x_m, p.y_m] for p in route.points], dtype=float)
        seg = np.diff(pts, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        keep = np.concatenate([[True], seg_len > MIN_SEGMENT_M])  # drop repeated points
        pts = pts[keep]
        self.route_id = route.route_id
        self.lane_width_m = route.lane_width_m
        self.points = pts
        self.left = np.array([p.left_bound_m for p in route.points])[keep]
        self.right = np.array([p.right_bound_m for p in route.points])[keep]
        self.speed = np.array([p.speed_limit_mps for p in route.points])[keep]
        if len(pts) < 2:
            raise ValueError(f"route {route.route_id!r} has fewer than two distinct points")
        seg = np.diff(pts, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.tangents = seg / self.seg_len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length_m = float(self.s[-1])
        self.heading = np.unwrap(np.arctan2(self.tangents[:, 1], self.tangents[:, 0]))
        self.normals = np.stack([-self.tangents[:, 1], self.tangents[:, 0]], axis=1)
        self._last_seg = len(self.seg_len) - 1
        same = bool(np.all(self.speed == self.speed[0]))
        self._speed_const = float(self.speed[0]) if same else None

    def project(self, x_m: float, y_m: float) -> tuple[float, float]:
        """(arc length, signed lateral offset, left positive) of the nearest route point."""
        s, lat = self.project_many(np.array([[x_m, y_m]]))
        return float(s[0]), float(lat[0])

    def project_many(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`project` of ``(M, 2)`` points at once (one numpy pass, no Python loop)."""
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        d = p[:, None, :] - self.points[None, :-1]  # (M, S, 2)
        t_raw = (d[..., 0] * self.tangents[:, 0] + d[..., 1] * self.tangents[:, 1]) / self.seg_len
        t = np.minimum(np.maximum(t_raw, 0.0), 1.0)
        # the first and last segments extend beyond the ends
        t[:, 0] = np.minimum(t_raw[:, 0], 1.0)
        t[:, -1] = np.maximum(t_raw[:, -1], 0.0)
        along = t * self.seg_len
        fx = self.points[:-1, 0] + along * self.tangents[:, 0]
        fy = self.points[:-1, 1] + along * self.tangents[:, 1]
        ex, ey = p[:, 0:1] - fx, p[:, 1:2] - fy
        i = np.argmin(np.sqrt(ex * ex + ey * ey), axis=1)
        rows = np.arange(len(p))
        s = self.s[i] + t[rows, i] * self.seg_len[i]
        tan = self.tangents[i]
        lat = tan[:, 0] * ey[rows, i] - tan[:, 1] * ex[rows, i]
        return s, lat

    def _index(self, s: np.ndarray) -> np.ndarray:
        i = np.searchsorted(self.s, s, side="right") - 1
        # np.clip's overhead is ~5 us per call; this is the same clamp
        return np.maximum(np.minimum(i, self._last_seg), 0)

    def centre(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        i = self._index(s)
        return self.points[i] + (s - self.s[i])[..., None] * self.tangents[i]

    def tangent(self, s: np.ndarray) -> np.ndarray:
        return self.tangents[self._index(np.asarray(s, dtype=float))]

    def heading_rad(self, s_m: float) -> float:
        """The road's heading at arc length ``s_m`` (its segment's, unwrapped)."""
        return float(self.heading[self._index(np.asarray(s_m, dtype=float))])

    def normal(self, s: np.ndarray) -> np.ndarray:
        return self.normals[self._index(np.asarray(s, dtype=float))]

    def centre_normal(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`centre` and :meth:`normal` with one segment lookup."""
        s = np.asarray(s, dtype=float)
        i = self._index(s)
        return self.points[i] + (s - self.s[i])[..., None] * self.tangents[i], self.normals[i]

    def _interp(self, s: np.ndarray, values: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=float), self.s, values)

    def left_m(self, s: np.ndarray) -> np.ndarray:
        return self._interp(s, self.left)

    def right_m(self, s: np.ndarray) -> np.ndarray:
        return self._interp(s, self.right)

    def speed_limit_mps(self, s: np.ndarray) -> np.ndarray:
        return self._interp(s, self.speed)

    def speed_limit_at(self, s_m: float) -> float:
        """:meth:`speed_limit_mps` at one arc length (no numpy call when the limit is uniform)."""
        if self._speed_const is not None:
            return self._speed_const
        return float(np.interp(s_m, self.s, self.speed))

    def curvature(self, s: np.ndarray, ds_m: float = 1.0) -> np.ndarray:
        """Heading change per metre, smoothed over ``2 ds_m`` (0 on straight segments)."""
        s = np.asarray(s, dtype=float)
        h = lambda q: self.heading[self._index(q)]  # noqa: E731
        return (h(s + ds_m) - h(s - ds_m)) / (2.0 * ds_m)

    def pose(self, s: float) -> RoutePose:
        return RoutePose(
            centre=self.centre(s),
            tangent=self.tangent(s),
            normal=self.normal(s),
            left_m=float(self.left_m(s)),
            right_m=float(self.right_m(s)),
            speed_limit_mps=float(self.speed_limit_mps(s)),
        )
