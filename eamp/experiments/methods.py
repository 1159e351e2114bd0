"""The compared methods as pure configuration of one stack (paper sec. V baselines).

The four methods run the *same* processes (world, trigger, strategy, controller); they differ
only in the trigger's coordination policy (RDA: none, PCS: periodic, OCP: confidence, EAMP:
PC-SET with the compact gate). Every method that can raise a trigger asks the same compact
strategy student, so the comparison isolates *when* semantic reasoning is invoked.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

LatencyName = Literal["measured", "paper"]
LATENCY_PROFILES: tuple[str, ...] = ("measured", "paper")


class Method(BaseModel):
    """How one method configures the trigger and strategy services."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    label: str = Field(description="the name used in the paper's tables")
    trigger_policy: Literal["none", "periodic", "confidence", "pcset"]
    trigger_backend: str = "compact"
    strategy_backend: str = "compact"
    description: str = ""

    @property
    def needs_gate(self) -> bool:
        """The trigger loads a gate model (only PC-SET has one)."""
        return self.trigger_policy == "pcset" and self.trigger_backend == "compact"

    @property
    def needs_camera(self) -> bool:
        """Someone reads camera frames: the gate, or the student when an edge is answered.
        RDA never triggers, so its world renders nothing (same simulation, less CPU)."""
        return self.trigger_policy != "none"

    @property
    def needs_student(self) -> bool:
        """The strategy service is asked at all (RDA never triggers, so it needs no model)."""
        return self.trigger_policy != "none" and self.strategy_backend == "compact"


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            name="rda",
            label="RDA",
            trigger_policy="none",
            description="geometric MPC only, never asks for semantic reasoning",
        ),
        Method(
            name="pcs",
            label="PCS",
            trigger_policy="periodic",
            description="queries the strategy model at fixed intervals",
        ),
        Method(
            name="ocp",
            label="OCP",
            trigger_policy="confidence",
            description="queries when a tracked object's perception confidence is low",
        ),
        Method(
            name="eamp",
            label="EAMP",
            trigger_policy="pcset",
            description="PC-SET (compact gate + m-of-K filter) triggers the compact student",
        ),
    )
}


class UnknownMethodError(ValueError):
    pass


class MissingModelError(RuntimeError):
    """A method needs a model file that is not there; the message says which and how to fix."""


def get_method(name: str) -> Method:
    m = METHODS.get(name.strip().lower())
    if m is None:
        raise UnknownMethodError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    return m


def check_latency_profile(name: str) -> str:
    if name not in LATENCY_PROFILES:
        raise ValueError(f"unknown latency profile {name!r}; known: {', '.join(LATENCY_PROFILES)}")
    return name


def service_env(method: Method, latency_profile: str) -> dict[str, dict[str, str]]:
    """Per service, the environment variables that make this method (on top of the user's)."""
    check_latency_profile(latency_profile)
    return {
        "trigger": {
            "EAMP_TRIGGER_POLICY": method.trigger_policy,
            "EAMP_TRIGGER_BACKEND": method.trigger_backend,
            "EAMP_TRIGGER_LATENCY": latency_profile,
        },
        "strategy": {
            "EAMP_STRATEGY_BACKEND": method.strategy_backend,
            "EAMP_STRATEGY_LATENCY_PROFILE": latency_profile,
            "EAMP_STRATEGY_PORT": "0",  # several stacks share the machine: any free port
        },
        "controller": {},
    }


def model_paths(env: Mapping[str, str] | None = None) -> tuple[Path, Path]:
    """(gate checkpoint, student checkpoint) as the services resolve them from ``env``."""
    from services.strategy.config import DEFAULT_CHECKPOINT as STUDENT
    from services.trigger.settings import DEFAULT_CHECKPOINT as GATE

    env = os.environ if env is None else env
    gate = env.get("EAMP_TRIGGER_CHECKPOINT") or str(GATE)
    student = env.get("EAMP_STRATEGY_CHECKPOINT_PATH") or str(STUDENT)
    return Path(gate), Path(student)


def check_models(method: Method, env: Mapping[str, str] | None = None) -> None:
    """Raise :class:`MissingModelError` when ``method`` needs a model file that is missing."""
    gate, student = model_paths(env)
    missing = []
    if method.needs_gate and not gate.is_file():
        missing.append(
            f"the compact PC-SET gate {gate} (train it with `eamp train gate`, or set "
            "EAMP_TRIGGER_CHECKPOINT)"
        )
    if method.needs_student and not student.is_file():
        missing.append(
            f"the compact strategy student {student} (shipped by the distillation step; "
            "set EAMP_STRATEGY_CHECKPOINT_PATH to use another file)"
        )
    if missing:
        raise MissingModelError(
            f"method {method.name!r} needs a model that is not shipped: " + "; ".join(missing)
        )
