"""Settings of the controller service (env prefix ``EAMP_CONTROLLER_``), built at start-up."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, ClassVar

from pydantic import Field, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from services.controller.backoff import BackoffSettings
from services.controller.jit import JIT_CACHE_ENV
from shared.settings import ServiceSettings, csv_list


class ControllerSettings(ServiceSettings):
    """Which templates and solver, whom to wait for in lockstep, how long to hold."""

    model_config = SettingsConfigDict(
        env_prefix="EAMP_CONTROLLER_", env_nested_delimiter="__", extra="ignore"
    )
    # read where the compiled solver is built, not a setting of its own
    EXTRA_ENV: ClassVar[tuple[str, ...]] = (JIT_CACHE_ENV,)

    templates: Path | None = Field(None, description="controller TOML (default: packaged)")
    solver: str | None = Field(None, description="override the config's solver name")
    rescue_solver: str | None = Field(
        None,
        description="solver tried once when the primary fails both starts, e.g. ipopt (none "
        "by default; '' or none: no rescue; its commands have fallback=rescue_solver)",
    )
    rescue_max_iter: int = Field(100, ge=1, description="iteration cap of the rescue solver")
    heading_margin_rad: float | None = Field(
        None,
        ge=0.0,
        le=1.6,
        description="override the config's heading_margin_rad: obstacle ellipses hold for the "
        "ego's headings within this margin of its current one (none: the config's, 0)",
    )
    upstream: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["trigger", "strategy"],
        description="lockstep participants whose acks tick k waits for (empty: none); "
        "one that is gone is not, nor the strategy while the trigger is (it acks after it)",
    )
    hold_s: float = Field(3.0, ge=0.0, description="minimum hold of sigma_t after a trigger")
    lockstep_wait_s: float = Field(
        30.0, gt=0.0, description="wall-clock wait for tick k's inputs before using the newest"
    )
    budget_in_lockstep: bool = Field(
        False, description="enforce the solve time budget in lockstep (off: deterministic)"
    )
    backoff: BackoffSettings = Field(
        default_factory=BackoffSettings,
        description="back up a little when stuck close behind what a pass is to clear",
    )

    _csv = field_validator("upstream", mode="before")(csv_list)

    @field_validator("rescue_solver", "heading_margin_rad", mode="before")
    @classmethod
    def _none(cls, value: object) -> object:
        """'' and 'none' mean None (an environment variable cannot be null)."""
        if isinstance(value, str) and value.strip().lower() in ("", "none"):
            return None
        return value
