"""Oriented boxes: corners and separating-axis overlap, vectorised over many boxes.

Used by collision detection (sim) and by the TTC metric, so both agree on what "touching" means.
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def box_corners(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Corners (..., 4, 2) of boxes centred at (x, y), counter-clockwise from front-left."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    yaw = np.asarray(yaw, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    hl = np.asarray(length, dtype=float) / 2.0
    hw = np.asarray(width, dtype=float) / 2.0
    shape = np.broadcast_shapes(x.shape, y.shape, c.shape, hl.shape, hw.shape)
    fx, fy = hl * c, hl * s  # half length along the heading
    lx, ly = -hw * s, hw * c  # half width to the left
    out = np.empty((*shape, 4, 2))
    out[..., 0, 0], out[..., 0, 1] = x + fx + lx, y + fy + ly
    out[..., 1, 0], out[..., 1, 1] = x - fx + lx, y - fy + ly
    out[..., 2, 0], out[..., 2, 1] = x - fx - lx, y - fy - ly
    out[..., 3, 0], out[..., 3, 1] = x + fx - lx, y + fy - ly
    return out


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test between corner arrays ``a`` and ``b`` (broadcast over ``...``).

    ``a`` and ``b`` are (..., 4, 2) rectangles. Touching counts as overlap.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a, b = np.broadcast_arrays(a, b)
    # candidate axes: two edge normals of each rectangle -> (..., 4, 2)
    ea = a[..., [1, 2], :] - a[..., [0, 1], :]
    eb = b[..., [1, 2], :] - b[..., [0, 1], :]
    axes = np.concatenate([ea, eb], axis=-2)  # (..., 4, 2)
    pa = np.einsum("...kd,...cd->...kc", axes, a)  # (..., 4 axes, 4 corners)
    pb = np.einsum("...kd,...cd->...kc", axes, b)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep.any(-1)


def box_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Approximate clearance between rectangles: min corner-to-edge distance, 0 if overlapping.

    Exact for separated convex rectangles (the closest pair involves a corner of one).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a, b = np.broadcast_arrays(a, b)

    def corner_edge(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        # distance of each corner of p to each edge of q: (..., 4, 4)
        q0 = q
        q1 = np.roll(q, -1, axis=-2)
        e = q1 - q0  # (..., 4, 2)
        pp = p[..., :, None, :] - q0[..., None, :, :]  # (..., 4p, 4e, 2)
        ee = (e * e).sum(-1)[..., None, :]
        t = np.clip((pp * e[..., None, :, :]).sum(-1) / np.maximum(ee, 1e-12), 0.0, 1.0)
        proj = q0[..., None, :, :] + t[..., None] * e[..., None, :, :]
        return np.linalg.norm(p[..., :, None, :] - proj, axis=-1).min(axis=(-1, -2))

    d = np.minimum(corner_edge(a, b), corner_edge(b, a))
    return np.where(boxes_overlap(a, b), 0.0, d)
