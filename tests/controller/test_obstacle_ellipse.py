"""The obstacle ellipse, the SMPC's hard bound: outside it, may the boxes touch?

``predict_obstacles`` circumscribes the Minkowski sum of the object's box and the ego's box
taken at its heading (and every heading within ``heading_margin_rad`` of it). Until
2026-12-22 it took the ego's box at the object's heading, so a turned ego's corner reached
past the flanks (found in ``logistics-hard`` seed 2016 with PCS and the rescue solver,
docs/controller.md); ``_ellipse_values(..., aligned=True)`` rebuilds that old ellipse to show
what it let through.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.controller.prediction import SQRT2, predict_obstacles, turned_extents
from services.world.geometry import box_corners, boxes_overlap
from shared.messages import ObjectClass
from tests.controller.canned import ego_at, obj

SCOOTER = obj(1, 0.0, 0.0, vx_mps=2.0, cls=ObjectClass.TWO_WHEELER)
XS, YS = np.meshgrid(np.arange(-2.6, 2.6, 0.02), np.arange(-1.3, 1.3, 0.02))  # a 2 cm grid


def _ellipse_values(yaw: float, margin: float = 0.0, aligned: bool = False) -> np.ndarray:
    """(lx/a)^2 + (ly/b)^2 of ego poses on the grid, heading ``yaw``, against the scooter's
    ellipse (>= 1: outside). The ellipse depends on the ego's heading, not its position;
    ``aligned``: the one from before 2026-12-22, the ego's box at the scooter's heading."""
    ego = ego_at(yaw_rad=yaw)
    row = predict_obstacles(ego, [SCOOTER], 1, 1, 0.3, margin)[0, 0]
    if aligned:
        row[4] = SQRT2 * 0.5 * (SCOOTER.length_m + ego.length_m)
        row[5] = SQRT2 * 0.5 * (SCOOTER.width_m + ego.width_m)
    dx, dy = XS - row[0], YS - row[1]
    lx, ly = row[2] * dx + row[3] * dy, -row[3] * dx + row[2] * dy
    return (lx / row[4]) ** 2 + (ly / row[5]) ** 2


def _touching(yaw: float) -> np.ndarray:
    """Whether the ego's box at each grid pose touches the scooter's (separating axes)."""
    ego = ego_at()
    a = box_corners(XS, YS, np.full_like(XS, yaw), ego.length_m, ego.width_m)
    yaw_o = math.atan2(SCOOTER.vy_mps, SCOOTER.vx_mps)
    b = box_corners(0.0, 0.0, yaw_o, SCOOTER.length_m, SCOOTER.width_m)
    return boxes_overlap(a, np.broadcast_to(b, a.shape))


def _bad(yaw: float, margin: float = 0.0, aligned: bool = False) -> int:
    """Poses outside the ellipse whose boxes touch."""
    return int(np.sum((_ellipse_values(yaw, margin, aligned) >= 1.0) & _touching(yaw)))


def test_the_grid_covers_the_contact_region_and_the_old_ellipse_failed_a_turned_ego():
    assert _touching(0.0).sum() > 1000
    assert _bad(0.0, aligned=True) == 0
    assert _bad(0.31, aligned=True) > 100  # the fault: 204 touching poses outside it


@pytest.mark.parametrize("yaw", [0.0, 0.31, 0.8, -1.2, 2.9])
def test_outside_the_ellipse_the_boxes_never_touch_at_any_heading(yaw: float):
    assert _bad(yaw) == 0
    if yaw == 0.0:  # with no turn it is the aligned ellipse itself
        assert np.array_equal(_ellipse_values(yaw), _ellipse_values(yaw, aligned=True))


def test_turned_extents_bound_every_heading_within_the_margin():
    rng = np.random.default_rng(7)
    hl, hw = 0.8, 0.45
    for delta, margin in zip(rng.uniform(-4, 4, 200), rng.uniform(0, 0.6, 200), strict=True):
        a, b = turned_extents(hl, hw, np.array([delta]), float(margin))
        for d in np.linspace(delta - margin, delta + margin, 41):
            along = hl * abs(math.cos(d)) + hw * abs(math.sin(d))
            across = hl * abs(math.sin(d)) + hw * abs(math.cos(d))
            assert along <= a[0] + 1e-12 and across <= b[0] + 1e-12
    # tight: with no margin the extents are the rotated box's own
    a, b = turned_extents(hl, hw, np.array([0.31]), 0.0)
    assert a[0] == pytest.approx(hl * math.cos(0.31) + hw * math.sin(0.31))
    assert b[0] == pytest.approx(hl * math.sin(0.31) + hw * math.cos(0.31))


def test_the_margin_comes_from_the_config_and_the_node_setting_overrides_it(monkeypatch):
    from pydantic import ValidationError

    from services.controller.config import ConfigError, config_digest, load_config
    from services.controller.node import build_mpc
    from services.controller.settings import ControllerSettings

    assert load_config().heading_margin_rad == 0.0
    assert ControllerSettings().heading_margin_rad is None
    monkeypatch.setenv("EAMP_CONTROLLER_HEADING_MARGIN_RAD", "none")
    default = build_mpc(ControllerSettings(solver="fatrop")).config
    assert default.heading_margin_rad == 0.0
    monkeypatch.setenv("EAMP_CONTROLLER_HEADING_MARGIN_RAD", "0.2")
    wider = build_mpc(ControllerSettings(solver="fatrop")).config
    assert wider.heading_margin_rad == 0.2
    # the override is part of the configuration the SMPC is built from, and of its digest
    assert config_digest(wider) != config_digest(default)
    with pytest.raises(ValidationError, match="heading_margin_rad"):
        ControllerSettings(heading_margin_rad=-0.1)
    with pytest.raises(ConfigError, match="heading_margin_rad"):
        load_config(heading_margin_rad=2.0)


def test_the_mpc_solves_against_wider_ellipses_given_a_margin(mpc):
    from services.controller.config import load_config
    from services.controller.smpc import SemanticMPC
    from shared.messages import ObjectList
    from tests.controller.canned import straight_route

    aware = SemanticMPC(load_config(heading_margin_rad=0.1), solver="fatrop")
    aware.time_budget_ms = None
    ego = ego_at(speed_mps=2.0, yaw_rad=0.3)
    scene = ObjectList(sim_time_s=0.0, tick=0, objects=[obj(1, 8.0, 1.5, vx_mps=2.0)])
    rows = []
    for m in (mpc, aware):
        m.reset()
        cmd = m.make_step(ego, scene, straight_route(), None)
        assert cmd.solver_status == "ok"
        rows.append(m.last_obstacles[0, 0])
    (x0, *_, a0, b0), (x1, *_, a1, b1) = rows
    assert x0 == x1 and a1 > a0 and b1 > b0
    spec = aware.spec
    expect = predict_obstacles(ego, scene.objects, spec.n_obstacles, spec.horizon, spec.dt_s, 0.1)
    expect = expect[0, 0]
    assert np.array_equal(rows[1], expect)
