"""Privileged scene summary of one world state in the road frame (for the rule teacher,
the difficulty grade and the dataset card). Reads ground truth (``World.agents``), never
the camera. Pure apart from reading the in-process world.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from shared.messages import ObjectClass

LOOKAHEAD_M = 40.0
CROSSING_PHASES = ("crossing", "paused")
BRAKING_PHASES = ("braking", "stopped")
CUT_PHASES = ("cutting", "cut")


@dataclass(frozen=True)
class AgentRel:
    """One agent relative to the ego, in the road frame."""

    id: int
    name: str
    cls: str
    behaviour: str
    phase: str
    ds_m: float  # along the road, ahead positive (centre to centre)
    dd_m: float  # lateral, left positive
    gap_m: float  # bumper-to-bumper gap along the road (ds minus half lengths)
    speed_mps: float
    v_lat_mps: float  # lateral velocity in the road frame (left positive)
    width_m: float
    length_m: float
    lane_offset: int | None  # agent lane index minus ego lane index (None: off the lanes)
    in_path: bool  # laterally overlapping the ego corridor now


@dataclass(frozen=True)
class Scene:
    """What the teacher reads: ego speed, lanes, agents and the active anomaly."""

    time_s: float
    ego_speed_mps: float
    ego_lane: int | None
    ego_lane_width_m: float
    left_lane: int | None  # adjacent forward lane to the left (overtake target), if any
    room_left_m: float  # drivable room left of the ego lane's left edge
    room_right_m: float
    agents: tuple[AgentRel, ...]
    anomaly_kind: str | None  # kind of the newest anomaly with an onset, if any
    anomaly_agent: str | None
    anomaly_age_s: float | None
    map_kind: str
    variant: str
    extras: dict[str, Any] = field(default_factory=dict)

    def agent(self, name: str | None) -> AgentRel | None:
        return next((a for a in self.agents if a.name == name), None)

    def ahead_in_path(self, max_gap_m: float = LOOKAHEAD_M) -> list[AgentRel]:
        """Agents in the ego corridor ahead, nearest first."""
        out = [a for a in self.agents if a.in_path and a.gap_m > -1.0 and a.gap_m < max_gap_m]
        return sorted(out, key=lambda a: a.gap_m)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["agents"] = [asdict(a) for a in self.agents]
        return d


def read_scene(world: Any) -> Scene:
    """Summarise ``world`` (a services.world.World) at its current tick."""
    road = world.road
    ego = world.ego_state()
    s0, d0, h_ref = road.to_sd(ego.x_m, ego.y_m, world.ego_s_m)
    lane = road.lane_at(d0)
    ego_lane = None if lane is None else lane.index
    lane_w = lane.width_m if lane is not None else road.lanes[0].width_m
    left_lane = None
    if lane is not None:
        cands = [
            ln
            for ln in road.lanes
            if ln.direction == lane.direction and abs(ln.d_m - (lane.d_m + lane_w)) < 0.5 * lane_w
        ]
        left_lane = cands[0].index if cands else None
    lane_left_edge = lane.left_m if lane is not None else d0 + lane_w / 2
    lane_right_edge = lane.right_m if lane is not None else d0 - lane_w / 2
    room_left = road.drivable_left_m - lane_left_edge
    room_right = lane_right_edge - road.drivable_right_m
    half_corridor = ego.width_m / 2.0
    agents = []
    for a in world.agents:
        ds = a.s_m - s0
        dd = a.d_m - d0
        rel_yaw = a.yaw_rad - h_ref
        v_along = a.vx_mps * math.cos(h_ref) + a.vy_mps * math.sin(h_ref)
        v_lat = -a.vx_mps * math.sin(h_ref) + a.vy_mps * math.cos(h_ref)
        half_w = 0.5 * (abs(a.width_m * math.cos(rel_yaw)) + abs(a.length_m * math.sin(rel_yaw)))
        half_l = 0.5 * (abs(a.length_m * math.cos(rel_yaw)) + abs(a.width_m * math.sin(rel_yaw)))
        gap = ds - half_l - ego.length_m / 2.0
        alane = road.lane_at(a.d_m)
        agents.append(
            AgentRel(
                id=a.id,
                name=a.name,
                cls=a.cls.value if isinstance(a.cls, ObjectClass) else str(a.cls),
                behaviour=a.behaviour,
                phase=a.phase,
                ds_m=round(ds, 3),
                dd_m=round(dd, 3),
                gap_m=round(gap, 3),
                speed_mps=round(v_along, 3),
                v_lat_mps=round(v_lat, 3),
                width_m=a.width_m,
                length_m=a.length_m,
                lane_offset=None if (alane is None or ego_lane is None) else alane.index - ego_lane,
                in_path=abs(dd) < half_corridor + half_w + 0.2,
            )
        )
    onset = [x for x in world.anomalies if x.onset_s is not None]
    newest = max(onset, key=lambda x: x.onset_s) if onset else None
    inst = world.instance
    return Scene(
        time_s=world.time_s,
        ego_speed_mps=ego.speed_mps,
        ego_lane=ego_lane,
        ego_lane_width_m=lane_w,
        left_lane=left_lane,
        room_left_m=round(room_left, 3),
        room_right_m=round(room_right, 3),
        agents=tuple(agents),
        anomaly_kind=None if newest is None else newest.kind.value,
        anomaly_agent=None if newest is None else newest.agent_name,
        anomaly_age_s=None if newest is None else round(world.time_s - newest.onset_s, 3),
        map_kind=inst.layout.map.kind,
        variant=inst.layout.name,
    )
