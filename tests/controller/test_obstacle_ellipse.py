"""The obstacle ellipse, the SMPC's hard bound: outside it, may the boxes touch?

``predict_obstacles`` circumscribes the Minkowski sum of the object's box and the ego's box
*as if both had the same heading*. A known fault (twenty-second session, found in
``logistics-hard`` seed 2016 with PCS and the opt-in rescue solver, docs/controller.md): with
the ego turned against the object, its corner reaches past the ellipse on the flanks. The
strict xfail turns into a failure once the ellipse is made heading-aware, so this file must
be updated with the fix.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.controller.reference import predict_obstacles
from services.world.geometry import box_corners, boxes_overlap
from shared.messages import ObjectClass
from tests.controller.canned import ego_at, obj


def _ellipse_value(ego, o) -> float:
    """(lx/a)^2 + (ly/b)^2 of the ego's position against the object's ellipse (>= 1: outside)."""
    row = predict_obstacles(ego, [o], 1, 1, 0.3)[0, 0]
    dx, dy = ego.x_m - row[0], ego.y_m - row[1]
    lx, ly = row[2] * dx + row[3] * dy, -row[3] * dx + row[2] * dy
    return (lx / row[4]) ** 2 + (ly / row[5]) ** 2


def _touch(ego, o) -> bool:
    a = box_corners(ego.x_m, ego.y_m, ego.yaw_rad, ego.length_m, ego.width_m)
    b = box_corners(o.x_m, o.y_m, math.atan2(o.vy_mps, o.vx_mps), o.length_m, o.width_m)
    return bool(boxes_overlap(a, b))


def _poses(yaw_rad: float) -> list:
    """Ego poses around a scooter at the origin (heading +x), on a 2 cm grid."""
    xs, ys = np.arange(-2.6, 2.6, 0.02), np.arange(-1.3, 1.3, 0.02)
    return [ego_at(x_m=float(x), y_m=float(y), yaw_rad=yaw_rad) for x in xs for y in ys]


SCOOTER = obj(1, 0.0, 0.0, vx_mps=2.0, cls=ObjectClass.TWO_WHEELER)


def test_outside_the_ellipse_an_aligned_ego_never_touches():
    bad = [e for e in _poses(0.0) if _ellipse_value(e, SCOOTER) >= 1.0 and _touch(e, SCOOTER)]
    assert bad == []


@pytest.mark.xfail(strict=True, reason="the ellipse ignores the ego's heading (known fault)")
def test_outside_the_ellipse_a_turned_ego_never_touches():
    bad = [e for e in _poses(0.31) if _ellipse_value(e, SCOOTER) >= 1.0 and _touch(e, SCOOTER)]
    assert bad == []
