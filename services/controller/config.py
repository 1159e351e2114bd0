"""Controller configuration and strategy templates, validated when loaded (TOML).

``templates.toml`` holds the nominal configuration (theta_nom, P_nom rule) and one template per
strategy: theta = Gamma(s) (paper eq. 10) and the path rule Psi(s, P_nom) (eq. 11). Every model
forbids unknown keys, so a typo in the file is an error that names the field.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.messages import Strategy

DEFAULT_TEMPLATES = Path(__file__).with_name("templates.toml")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ThetaConfig(Strict):
    """theta = [w_s, w_u, lambda_eps, d_min, alpha_u] (paper eq. 2)."""

    w_s: float = Field(gt=0.0, description="path tracking weight")
    w_u: float = Field(ge=0.0, description="input regulation weight")
    lambda_eps: float = Field(gt=0.0, description="slack penalty of the soft obstacle margin")
    d_min_m: float = Field(ge=0.0, le=5.0, description="safety margin to predicted obstacles")
    alpha_u: float = Field(ge=0.0, le=1.0, description="scaling of the reference input")


class PathRule(Strict):
    """Psi(s, P_nom): how a strategy bends and times the nominal route.

    ``kind``: ``track`` follows the centreline, ``offset`` shifts laterally within the lane,
    ``lane_change`` moves to an adjacent lane (``pass_side``) to pass the object ahead and returns,
    ``stop`` halts ``stop_standoff_m`` before the first conflict ahead. Every kind scales the
    nominal speed by ``speed_scale`` and keeps ``gap_m + time_gap_s * v`` to an object in its
    path ahead.
    """

    kind: Literal["track", "offset", "lane_change", "stop"] = "track"
    speed_scale: float = Field(default=1.0, gt=0.0, le=1.5)
    gap_m: float = Field(default=2.0, ge=0.0, description="standstill gap to the object ahead")
    time_gap_s: float = Field(default=1.0, ge=0.0)
    band_margin_m: float = Field(
        default=0.3, ge=0.0, description="extra lateral margin deciding that an object is in path"
    )
    lateral_offset_m: float = Field(default=0.0, ge=0.0, description="offset: magnitude")
    offset_side: Literal["left", "right", "away"] = "away"
    transition_m: float = Field(default=10.0, gt=0.0, description="length of a lateral ramp")
    pass_clearance_m: float = Field(
        default=4.0, ge=0.0, description="lane_change: stay out this far before/after the object"
    )
    pass_side: Literal["left", "either"] = Field(
        default="left",
        description="lane_change: 'left', or 'either': the side with a lane, and with two "
        "the left unless something standing in it beside the object blocks the pass and the "
        "right lane is free there",
    )
    stop_standoff_m: float = Field(default=4.0, ge=0.0)
    comfort_decel_mps2: float = Field(default=1.5, gt=0.0)
    lookahead_m: float = Field(default=50.0, gt=0.0, description="objects farther are ignored")


class Template(Strict):
    description: str = ""
    theta: ThetaConfig
    path: PathRule = Field(default_factory=PathRule)


class LimitsConfig(Strict):
    speed_max_mps: float = Field(default=8.0, gt=0.0)
    steer_max_rad: float = Field(default=0.5, gt=0.0, lt=1.5)
    accel_mps2: float = Field(default=2.0, gt=0.0)
    decel_mps2: float = Field(default=4.0, gt=0.0)
    steer_rate_radps: float = Field(default=0.8, gt=0.0)


class ControllerConfig(Strict):
    """Problem shape, solver, limits and the strategy templates."""

    version: Literal[1] = 1
    horizon: int = Field(default=18, ge=2, le=100)
    dt_s: float = Field(default=0.3, gt=0.0)
    tick_dt_s: float = Field(default=0.05, gt=0.0, description="control period of the world")
    n_obstacles: int = Field(default=8, ge=1, le=32)
    solver: str = "fatrop"
    max_iter: int = Field(default=50, ge=1)
    time_budget_ms: float | None = Field(
        default=45.0, gt=0.0, description="a slower solve is a failure (None: no budget)"
    )
    w_rate: float = Field(default=0.5, ge=0.0, description="input rate smoothing weight")
    road_margin_m: float = Field(default=0.1, ge=0.0)
    heading_margin_rad: float = Field(
        default=0.0,
        ge=0.0,
        le=1.6,
        description="obstacle ellipses hold for the ego's headings within this margin of its "
        "current one (0: the current heading only)",
    )
    emergency_decel_mps2: float = Field(
        default=6.0, gt=0.0, description="braking of the last fallback: the vehicle's full brake"
    )
    plan_max_age_s: float = Field(default=1.5, gt=0.0, description="shifted plan fallback age")
    prediction: Literal["straight", "road"] = Field(
        default="straight",
        description="obstacle predictions: 'straight', constant velocity in the plane (the "
        "paper's), or 'road', constant velocity in route coordinates, so an object near the "
        "route follows its bends (opt-in: docs/controller.md)",
    )
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    nominal: Template
    strategies: dict[Strategy, Template]

    @model_validator(mode="after")
    def _every_strategy(self) -> ControllerConfig:
        missing = [s.value for s in Strategy if s not in self.strategies]
        if missing:
            raise ValueError(f"strategies: missing templates for {missing}")
        return self

    def template(self, strategy: Strategy | None) -> Template:
        """Gamma/Psi lookup: the nominal template when no strategy is active."""
        return self.nominal if strategy is None else self.strategies[Strategy(strategy)]


#: settings added after datasets and results recorded digests: at these values they are left
#: out of the digest, which is then the one those records hold
ADDED_LATER: dict[str, object] = {"prediction": "straight"}


def config_digest(config: ControllerConfig) -> str:
    """sha256 (first 16 hex) of the validated configuration, not of the file: what a dataset
    or a result records, so an edited copy of ``templates.toml`` under the same path shows."""
    dump = config.model_dump(mode="json")
    for key, default in ADDED_LATER.items():  # so digests recorded before them still match
        if dump.get(key) == default:
            del dump[key]
    blob = json.dumps(dump, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def loaded_digest(path: str | Path | None = None) -> str:
    """:func:`config_digest` of the configuration the controller loads from ``path`` (default:
    the packaged ``templates.toml``): what datasets, resumes and bench results compare."""
    return config_digest(load_config(path))


class ConfigError(ValueError):
    """A controller config file is missing, not TOML, or invalid; the message names it."""


def load_config(path: str | Path | None = None, **overrides: object) -> ControllerConfig:
    """Load and validate a controller TOML (default: the packaged ``templates.toml``)."""
    p = Path(path) if path is not None else DEFAULT_TEMPLATES
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read controller config: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    data.update(overrides)
    try:
        return ControllerConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{p}: invalid controller config:\n{exc}") from exc
