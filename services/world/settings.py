"""Settings of the world service (env prefix ``EAMP_WORLD_``), built at start-up."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from shared.settings import ServiceSettings, csv_list

_CAMERA_ALIASES = {"true": "stream", "1": "stream", "yes": "stream", "on": "stream"}
_CAMERA_ALIASES |= {"false": "off", "0": "off", "no": "off"}


def camera_alias(v: object) -> object:
    """The old boolean camera setting (EAMP_WORLD_CAMERA=true/false) keeps its meaning:
    stream/off; anything else is returned as it is."""
    if isinstance(v, bool):
        return "stream" if v else "off"
    if isinstance(v, str):
        return _CAMERA_ALIASES.get(v.strip().lower(), v)
    return v


class WorldSettings(ServiceSettings):
    """Which scenario and seed, lockstep or realtime, whom to wait for, how long to wait."""

    model_config = SettingsConfigDict(
        env_prefix="EAMP_WORLD_", env_nested_delimiter="__", extra="ignore"
    )

    scenario: str = Field("logistics-easy", description="shipped scenario name or file path")
    seed: int = Field(0, ge=0)
    mode: Literal["lockstep", "realtime"] = "lockstep"
    wait_for: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["controller"],
        description="services whose liveliness token must be visible before tick 0 (csv)",
    )
    start_timeout_s: float = Field(60.0, gt=0.0, description="wall-clock wait for wait_for")
    start_anyway: bool = Field(False, description="start after start_timeout_s instead of abort")
    command_timeout_s: float = Field(
        60.0,
        gt=0.0,
        description="lockstep: wall-clock wait for tick k's command before the watchdog brakes "
        "(longer than the controller's own wait for its upstream acks)",
    )
    realtime_watchdog_s: float = Field(
        0.5, gt=0.0, description="realtime: brake when no command is fresher than this (wall s)"
    )
    episode_time_limit_s: float | None = Field(
        None, gt=0.0, description="override the scenario's time limit (sim seconds)"
    )
    camera_width: int = Field(320, ge=64)
    camera_height: int = Field(240, ge=48)
    jpeg_quality: int = Field(80, ge=10, le=100)
    camera: Literal["stream", "query", "off"] = Field(
        "stream",
        description="stream: render and publish the frame every tick; query: render only the "
        "frames asked for on the world/camera queryable (from the kept scene of that tick: "
        "the same bytes), the tick says so; off: no camera (RDA: nobody reads frames). "
        "true/false mean stream/off",
    )
    camera_history_ticks: int = Field(
        64,
        ge=16,
        description="query mode: how many recent ticks' frames can still be asked for (a gate "
        "clip spans 7)",
    )
    route_period_s: float = Field(1.0, gt=0.0, description="re-publish the route every ... sim s")
    episode_id: str = Field("", description="default: <scenario>-s<seed>")
    linger_s: float = Field(0.5, ge=0.0, description="wall time to stay up after the end status")
    serve: bool = Field(
        False,
        description="run episode after episode on request (the world/episode queryable, "
        "docs/protocol.md) until stopped, instead of the one episode of these settings; "
        "a request's fields override scenario, seed, mode, episode_id, the time limit, "
        "camera and wait_for",
    )

    _csv = field_validator("wait_for", mode="before")(csv_list)

    _camera = field_validator("camera", mode="before")(camera_alias)
