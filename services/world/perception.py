"""Perception proxy for the paper's 64-line LiDAR: range, occlusion and confidence.

An object is seen when it is within range and at least ``min_visible`` of the rays sampled
across its angular extent (from the sensor) are not blocked by a nearer object. Confidence is
high for known classes (car, two-wheeler, pedestrian: ~0.9-0.97, slightly lower far away and
when partly occluded) and low for unknown obstacles (~0.3): the OCP baseline keys on that.
Deterministic: no noise is drawn, so snapshots and seeds reproduce exactly.
"""

from __future__ import annotations

import numpy as np

RAYS_PER_OBJECT = 7
KNOWN_CONF = 0.97
UNKNOWN_CONF = 0.32


_SIGN_F = np.array([1.0, -1.0, -1.0, 1.0])  # corner order of geometry.box_corners
_SIGN_L = np.array([1.0, 1.0, -1.0, -1.0])


def visibility(
    sx: float,
    sy: float,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    rays: int = RAYS_PER_OBJECT,
    dist: np.ndarray | None = None,
) -> np.ndarray:
    """Fraction (N,) of each box's angular extent seen from (sx, sy) not hidden by nearer ones.

    ``dist`` (optional): the centre distances ``np.hypot(x - sx, y - sy)`` if the caller has
    them already. Written for few array calls (it runs every tick); the corners are the
    same floats as :func:`geometry.box_corners` gives (x - a == x + (-a) in IEEE arithmetic).
    """
    n = len(x)
    if n == 0:
        return np.zeros(0)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    hl = np.asarray(length, dtype=float) / 2.0
    hw = np.asarray(width, dtype=float) / 2.0
    fx, fy = hl * c, hl * s  # half length along the heading
    lx, ly = -hw * s, hw * c  # half width to the left
    cx = (x[:, None] + fx[:, None] * _SIGN_F) + lx[:, None] * _SIGN_L  # (N, 4) corners
    cy = (y[:, None] + fy[:, None] * _SIGN_F) + ly[:, None] * _SIGN_L
    centre_ang = np.arctan2(y - sy, x - sx)  # (N,)
    ca = np.arctan2(cy - sy, cx - sx) - centre_ang[:, None]
    ca = (ca + np.pi) % (2 * np.pi) - np.pi
    lo, hi = ca.min(axis=1), ca.max(axis=1)  # relative to each centre
    if dist is None:
        dist = np.hypot(x - sx, y - sy)
    # rays across each object's extent (N, R) as unit vectors; object j's extent is the cone
    # between its two extreme corner directions (< pi wide), so "ray inside cone j" is two
    # cross-product signs (no angle wrapping needed)
    frac = (np.arange(rays) + 0.5) / rays if rays != RAYS_PER_OBJECT else _FRAC
    a_lo, a_hi = centre_ang + lo, centre_ang + hi
    ray_ang = a_lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    rx, ry = np.cos(ray_ang), np.sin(ray_ang)
    lx, ly = np.cos(a_lo), np.sin(a_lo)
    hx, hy = np.cos(a_hi), np.sin(a_hi)
    rx3, ry3 = rx[:, :, None], ry[:, :, None]
    # fl(a - b) >= 0 exactly when a >= b (IEEE subtraction is exact in sign), so the two
    # cross-product signs need no subtraction
    inside = (lx * ry3 >= ly * rx3) & (rx3 * hy >= ry3 * hx)  # (N, R, N)
    nearer = dist[None, :] < dist[:, None] - 0.05  # (N, N): j nearer than i (never i itself)
    inside &= nearer[:, None, :]
    blocked = inside.any(axis=2)  # (N, R)
    return 1.0 - blocked.sum(axis=1) / rays  # == 1 - mean: an integer count over rays


_FRAC = (np.arange(RAYS_PER_OBJECT) + 0.5) / RAYS_PER_OBJECT


def confidence(
    is_unknown: np.ndarray, dist_m: np.ndarray, visible: np.ndarray, range_m: float
) -> np.ndarray:
    """Detection confidence per object (see module doc)."""
    # np.minimum(np.maximum(.)) is np.clip, value for value, at half the call cost
    base = np.where(is_unknown, UNKNOWN_CONF, KNOWN_CONF)
    far = 1.0 - 0.1 * np.minimum(np.maximum(dist_m / range_m, 0.0), 1.0)
    occl = 0.85 + 0.15 * np.minimum(np.maximum(visible, 0.0), 1.0)
    return np.minimum(np.maximum(base * far * occl, 0.0), 1.0)


def confidence_in_range(
    base: np.ndarray, dist_m: np.ndarray, visible: np.ndarray, range_m: float
) -> np.ndarray:
    """:func:`confidence` for objects within range, given ``base`` (KNOWN_CONF/UNKNOWN_CONF per
    object): the same floats with the clips left out, because inside the range every clip is
    the identity (0 <= dist/range <= 1 as IEEE division is monotonic, the visible fraction is
    k/rays in [0, 1], and the product is in (0, 0.97])."""
    return base * (1.0 - 0.1 * (dist_m / range_m)) * (0.85 + 0.15 * visible)
