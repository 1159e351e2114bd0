"""Perception proxy for the paper's 64-line LiDAR: range, occlusion and confidence.

An object is seen when it is within range and at least ``min_visible`` of the rays sampled
across its angular extent (from the sensor) are not blocked by a nearer object. Confidence is
high for known classes (car, two-wheeler, pedestrian: ~0.9-0.97, slightly lower far away and
when partly occluded) and low for unknown obstacles (~0.3): the OCP baseline keys on that.
Deterministic: no noise is drawn, so snapshots and seeds reproduce exactly.
"""

from __future__ import annotations

import numpy as np

from services.world.geometry import box_corners

RAYS_PER_OBJECT = 7
KNOWN_CONF = 0.97
UNKNOWN_CONF = 0.32


def visibility(
    sx: float,
    sy: float,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    rays: int = RAYS_PER_OBJECT,
) -> np.ndarray:
    """Fraction (N,) of each box's angular extent seen from (sx, sy) not hidden by nearer ones."""
    n = len(x)
    if n == 0:
        return np.zeros(0)
    corners = box_corners(x, y, yaw, length, width)  # (N, 4, 2)
    centre_ang = np.arctan2(y - sy, x - sx)  # (N,)
    ca = np.arctan2(corners[..., 1] - sy, corners[..., 0] - sx) - centre_ang[:, None]
    ca = (ca + np.pi) % (2 * np.pi) - np.pi
    lo, hi = ca.min(axis=1), ca.max(axis=1)  # relative to each centre
    dist = np.hypot(x - sx, y - sy)
    # rays across each object's extent (N, R) as unit vectors; object j's extent is the cone
    # between its two extreme corner directions (< pi wide), so "ray inside cone j" is two
    # cross-product signs (no angle wrapping needed)
    frac = (np.arange(rays) + 0.5) / rays
    ray_ang = centre_ang[:, None] + lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    rx, ry = np.cos(ray_ang), np.sin(ray_ang)
    lx, ly = np.cos(centre_ang + lo), np.sin(centre_ang + lo)
    hx, hy = np.cos(centre_ang + hi), np.sin(centre_ang + hi)
    rx3, ry3 = rx[:, :, None], ry[:, :, None]
    inside = ((lx * ry3 - ly * rx3) >= 0) & ((rx3 * hy - ry3 * hx) >= 0)  # (N, R, N)
    nearer = dist[None, :] < dist[:, None] - 0.05  # (N, N): j nearer than i
    np.fill_diagonal(nearer, False)
    blocked = (inside & nearer[:, None, :]).any(axis=2)  # (N, R)
    return 1.0 - blocked.mean(axis=1)


def confidence(is_unknown: np.ndarray, dist_m: np.ndarray, visible: np.ndarray, range_m: float):
    """Detection confidence per object (see module doc)."""
    base = np.where(is_unknown, UNKNOWN_CONF, KNOWN_CONF)
    far = 1.0 - 0.1 * np.clip(dist_m / range_m, 0.0, 1.0)
    occl = 0.85 + 0.15 * np.clip(visible, 0.0, 1.0)
    return np.clip(base * far * occl, 0.0, 1.0)
