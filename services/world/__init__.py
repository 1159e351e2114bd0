"""World service: an embedded deterministic driving simulator (scenarios, camera, perception,
metrics, snapshot/restore) and its bus node.

Public in-process API (see docs/world.md)::

    from services.world import World, list_scenarios, load_scenario

    world = World.from_scenario("highway-brake", seed=0)
    while not world.done:
        world.step(speed_mps=4.0, steer_rad=0.0)     # 20 Hz, world.dt_s == 0.05
    world.ego_state(); world.perceive(); world.route(); world.camera_frame()
    snap = world.snapshot(); world.restore(snap)     # exact replay
    world.metrics(trigger_events=[...], decisions=[...])

Modules: ``road`` (map, lane graph, A*), ``dynamics`` (ego bicycle), ``behaviours`` (agent
policies + triggers, registry ``BEHAVIOURS``), ``scenarios`` (files), ``sim`` (World),
``perception``, ``render`` (camera, BEV), ``metrics`` (pure functions: TTC, SVar, trigger
delay, ...), ``autopilot`` (PurePursuit, CautiousPursuit: simple drivers), ``node`` (bus).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# name -> module: imported on first use (PEP 562), so ``python -m services.world`` and the
# other packages that import one submodule do not pay for all of them (numpy, the renderer)
# before their command line is up, where Ctrl-C is handled
_EXPORTS = {
    "CautiousPursuit": "autopilot",
    "PurePursuit": "autopilot",
    "BEHAVIOURS": "behaviours",
    "AnomalyRecord": "behaviours",
    "idm_accel": "behaviours",
    "register": "behaviours",
    "EgoDynState": "dynamics",
    "EgoLimits": "dynamics",
    "bicycle_step": "dynamics",
    "Scenario": "scenarios",
    "ScenarioError": "scenarios",
    "list_scenarios": "scenarios",
    "load_scenario": "scenarios",
    "AgentTruth": "sim",
    "Collision": "sim",
    "Outcome": "sim",
    "RoadDeparture": "sim",
    "World": "sim",
    "WorldSnapshot": "sim",
}
__all__ = [  # the keys of _EXPORTS (a test checks)
    "BEHAVIOURS",
    "AgentTruth",
    "AnomalyRecord",
    "CautiousPursuit",
    "Collision",
    "EgoDynState",
    "EgoLimits",
    "Outcome",
    "PurePursuit",
    "RoadDeparture",
    "Scenario",
    "ScenarioError",
    "World",
    "WorldSnapshot",
    "bicycle_step",
    "idm_accel",
    "list_scenarios",
    "load_scenario",
    "register",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


if TYPE_CHECKING:
    from services.world.autopilot import CautiousPursuit, PurePursuit
    from services.world.behaviours import BEHAVIOURS, AnomalyRecord, idm_accel, register
    from services.world.dynamics import EgoDynState, EgoLimits, bicycle_step
    from services.world.scenarios import Scenario, ScenarioError, list_scenarios, load_scenario
    from services.world.sim import (
        AgentTruth,
        Collision,
        Outcome,
        RoadDeparture,
        World,
        WorldSnapshot,
    )
