"""Occlusion and confidence of the perception proxy (pure functions)."""

from __future__ import annotations

import numpy as np
import pytest

from services.world.perception import KNOWN_CONF, UNKNOWN_CONF, confidence, visibility


def vis(*boxes, sx=0.0, sy=0.0):
    a = np.array(boxes, dtype=float)
    return visibility(sx, sy, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])


def test_hidden_half_hidden_and_free():
    # a wide box at 10 m hides a small one at 20 m right behind it; a box at 20 m offset by
    # half the blocker's angular width is partly hidden; one far to the side is free
    v = vis((10, 0, 0, 1, 4), (20, 0, 0, 1, 1), (20, 4.0, 0, 1, 2), (20, 15, 0, 1, 1))
    assert v[0] == 1.0
    assert v[1] == 0.0
    assert 0.0 < v[2] < 1.0
    assert v[3] == 1.0


def test_occlusion_behind_the_sensor_wraps_correctly():
    # both boxes straight behind (bearing ~ pi): the nearer hides the farther
    v = vis((-10, 0.0, 0, 1, 4), (-20, 0.0, 0, 1, 1), (-20, 0.3, 0, 1, 1))
    assert v[0] == 1.0 and v[1] == 0.0 and v[2] == 0.0


def test_confidence_known_high_unknown_low():
    c = confidence(np.array([False, True]), np.array([10.0, 10.0]), np.array([1.0, 1.0]), 40.0)
    assert c[0] == pytest.approx(KNOWN_CONF * (1 - 0.1 * 0.25))
    assert c[1] == pytest.approx(UNKNOWN_CONF * (1 - 0.1 * 0.25))
    partly = confidence(np.array([False]), np.array([10.0]), np.array([0.5]), 40.0)
    assert partly[0] < c[0]
