"""Key expressions of the EAMP bus, all under one namespace (default ``eamp/robot0``)."""

from __future__ import annotations

from dataclasses import dataclass

from shared import messages as m


@dataclass(frozen=True)
class Keys:
    """The topics of one robot's stack; build one per namespace."""

    ns: str = "eamp/robot0"

    @property
    def camera(self) -> str:
        return f"{self.ns}/sensors/camera/front"

    @property
    def ego(self) -> str:
        return f"{self.ns}/state/ego"

    @property
    def objects(self) -> str:
        return f"{self.ns}/perception/objects"

    @property
    def route(self) -> str:
        return f"{self.ns}/route"

    @property
    def tick(self) -> str:
        return f"{self.ns}/world/tick"

    @property
    def trigger(self) -> str:
        return f"{self.ns}/trigger/event"

    @property
    def decision(self) -> str:
        return f"{self.ns}/strategy/decision"

    @property
    def command(self) -> str:
        return f"{self.ns}/control/cmd"

    @property
    def episode(self) -> str:
        return f"{self.ns}/episode/status"

    @property
    def strategy_query(self) -> str:
        return f"{self.ns}/strategy/query"

    @property
    def camera_query(self) -> str:
        """The world's queryable for camera frames rendered on request (camera mode query)."""
        return f"{self.ns}/world/camera"

    @property
    def episode_query(self) -> str:
        """The queryable of a world that serves episodes on request (``EAMP_WORLD_SERVE``)."""
        return f"{self.ns}/world/episode"

    def lockstep(self, service: str = "*") -> str:
        return f"{self.ns}/lockstep/{service}"

    def alive(self, service: str = "*") -> str:
        return f"{self.ns}/alive/{service}"

    def topics(self) -> dict[str, type[m.Message]]:
        """Every pub/sub topic with the message type it carries."""
        return {
            self.camera: m.CameraFrame,
            self.ego: m.EgoState,
            self.objects: m.ObjectList,
            self.route: m.Route,
            self.tick: m.WorldTick,
            self.trigger: m.TriggerEvent,
            self.decision: m.StrategyDecision,
            self.command: m.ControlCommand,
            self.episode: m.EpisodeStatus,
        }
