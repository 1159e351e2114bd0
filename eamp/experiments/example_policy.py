"""An example coordination policy as a plug-in: a method of your own without an edit of EAMP.

``ttc`` asks for semantic reasoning while some tracked object's constant-velocity time to
collision with the robot is below a threshold: the geometric trigger many planners use, and
a fifth method to compare with the paper's four. It needs no gate model and no pixels. The
TTC is the one the world's metrics report (``services.world.metrics``), from what the
trigger sees: the tracked objects and the ego state of the clip's newest tick.

    EAMP_PLUGINS=eamp.experiments.example_policy eamp run --scenario logistics-hard --method ttc
    EAMP_PLUGINS=eamp.experiments.example_policy eamp bench exp2 --methods rda,ttc,eamp

Every service imports the module (``EAMP_PLUGINS``), so the policy exists where the trigger
runs and the method where ``eamp`` plans the runs. Settings: ``EAMP_TTC_THRESHOLD_S``
(3) and ``EAMP_TTC_HORIZON_S`` (5, the metrics' horizon), validated at start.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from eamp.experiments.methods import Method, register_method
from services.trigger.clip import Clip
from services.trigger.policies import Decision, Policy, register_policy
from services.world.dynamics import slip_angle
from services.world.metrics import TTC_HORIZON_S, Box, front_ttc, pair_geometry
from shared.messages import EgoState, TrackedObject
from shared.settings import build_settings


class TTCSettings(BaseSettings):
    """The policy's own settings (``EAMP_TTC_*``)."""

    model_config = SettingsConfigDict(env_prefix="EAMP_TTC_", extra="ignore")

    threshold_s: float = Field(3.0, gt=0.0, description="trigger while some TTC is below this")
    horizon_s: float = Field(TTC_HORIZON_S, gt=0.0, description="look this far ahead")

    @model_validator(mode="after")
    def _within_horizon(self) -> TTCSettings:
        if self.threshold_s > self.horizon_s:  # a TTC beyond the horizon is never found
            raise ValueError(
                f"EAMP_TTC_THRESHOLD_S ({self.threshold_s:g}) must not exceed "
                f"EAMP_TTC_HORIZON_S ({self.horizon_s:g}): no TTC beyond the horizon is found"
            )
        return self


def ego_box(ego: EgoState) -> Box:
    """The robot's footprint moving along its course (yaw plus slip angle), as the world's
    TTC metric moves it."""
    course = ego.yaw_rad + slip_angle(ego.steer_rad)
    v = ego.speed_mps
    return Box(
        ego.x_m, ego.y_m, ego.yaw_rad, ego.length_m, ego.width_m,
        v * math.cos(course), v * math.sin(course),
    )  # fmt: skip


def worst_ttc(
    ego: EgoState, objects: list[TrackedObject], horizon_s: float
) -> tuple[float, TrackedObject] | None:
    """The smallest TTC within ``horizon_s`` and the object it is with; None: no conflict.
    Only objects ahead in the direction of travel (or touching) count, as in the metric."""
    if not objects:
        return None
    box = ego_box(ego)
    a = np.array(
        [[o.x_m, o.y_m, o.yaw_rad, o.length_m, o.width_m, o.vx_mps, o.vy_mps] for o in objects]
    )
    clearance, ttc = pair_geometry(box, a, horizon_s)
    ttc = front_ttc(box, a, clearance, ttc)
    i = int(ttc.argmin())
    return (float(ttc[i]), objects[i]) if math.isfinite(ttc[i]) else None


class TTCPolicy(Policy):
    """Triggers while the worst TTC is below the threshold (no temporal filter)."""

    name = "ttc"

    def __init__(self, threshold_s: float = 3.0, horizon_s: float = TTC_HORIZON_S) -> None:
        self.threshold_s = threshold_s
        self.horizon_s = horizon_s

    async def evaluate(self, clip: Clip) -> Decision:
        ego = clip.egos[-1] if clip.egos else None
        objs = clip.newest_objects
        if ego is None or objs is None:
            return Decision(False, False)
        worst = worst_ttc(ego, objs.objects, self.horizon_s)
        if worst is None or worst[0] >= self.threshold_s:
            return Decision(False, False)
        ttc, o = worst
        return Decision(True, True, f"time to collision {ttc:.1f} s with {o.cls.value} id={o.id}")


def _build(_settings: object) -> TTCPolicy:
    s = build_settings(TTCSettings)  # a bad value: one line naming the variable
    return TTCPolicy(s.threshold_s, s.horizon_s)


register_policy("ttc", _build)
register_method(
    Method(
        name="ttc",
        label="TTC",
        trigger_policy="ttc",
        description="queries the strategy student while some object's TTC is below a threshold",
    )
)
