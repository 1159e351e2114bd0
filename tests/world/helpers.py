"""Small scenario builders for world tests (dicts validated like files)."""

from __future__ import annotations

from typing import Any

from services.world.scenarios import Scenario, instantiate
from services.world.sim import World


def urban_map(**kw: Any) -> dict[str, Any]:
    return {
        "kind": "urban",
        "length_m": 150.0,
        "lanes_forward": 2,
        "lanes_backward": 1,
        "lane_width_m": 3.5,
        "sidewalk_width_m": 2.5,
        **kw,
    }


def make_world(
    agents: list[dict[str, Any]],
    seed: int = 0,
    ego: dict | None = None,
    map_: dict | None = None,
    **top: Any,
) -> World:
    data = {
        "name": "test",
        "map": map_ or urban_map(),
        "ego": {"lane": 0, "start_s_m": 10.0, "route_length_m": 110.0, **(ego or {})},
        "agents": agents,
        **top,
    }
    return World(instantiate(Scenario.model_validate(data), seed))
