"""Teachers F_T that propose s* for a keyframe (Algorithm 2, line 4), registered by name.

- ``privileged`` (default, embedded): documented rules over the ground-truth scene
  (:class:`eamp.distill.scene.Scene`). It is *deliberately not perfect*, like a zero-shot
  cloud VLM: it uses fixed distance thresholds that ignore the ego speed, checks the
  overtaking lane only ahead of the ego, and nudges past any narrow obstacle without looking
  at where in the lane it stands. Physical verification is what catches these mistakes.
- ``cloud``: the strategy service's ``teacher`` backend (Gemini or OpenAI-compatible, via
  shared.vlm), configured by the strategy settings (``EAMP_STRATEGY_TEACHER__*``); the key
  stays inside the client and is never logged.

Rules of the privileged teacher, first match wins (gaps are bumper to bumper, in metres):

1. a pedestrian crossing (or paused on) the road ahead within 35 m, in or entering the
   corridor: ``stop`` if gap < 12 m, else ``yield``;
2. an unknown static obstacle in the corridor within 35 m: ``nudge`` if it is at most 1.0 m
   wide; else ``overtake`` if the left lane looks free; else ``stop``;
3. a two-wheeler or car cutting into the ego lane within 20 m: ``yield`` if gap < 6 m, else
   ``follow``;
4. a lead braking hard or stopped in the corridor within 35 m: ``overtake`` if the left
   lane looks free; else ``stop`` if gap < 8 m; else ``follow``;
5. slow traffic in the corridor within 35 m: ``overtake`` if the left lane looks free, else
   ``follow``;
6. any other agent in the corridor within 20 m: ``follow``; otherwise ``cruise``.

"The left lane looks free": an adjacent forward lane exists and no agent is in it between
3 m behind and 25 m ahead of the ego (traffic closing in from farther behind is missed).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

from eamp.distill.scene import BRAKING_PHASES, CROSSING_PHASES, CUT_PHASES, AgentRel, Scene
from shared.messages import Strategy


@dataclass(frozen=True)
class Proposal:
    strategy: Strategy
    rule: str  # which rule fired / where the answer came from
    latency_ms: float = 0.0


class Teacher(abc.ABC):
    name: ClassVar[str]

    @abc.abstractmethod
    def propose(self, keyframe: Any) -> Proposal:
        """s* for one keyframe (:class:`eamp.distill.keyframes.Keyframe`)."""

    def close(self) -> None:
        return None


TEACHERS: dict[str, type[Teacher]] = {}


def register(cls: type[Teacher]) -> type[Teacher]:
    TEACHERS[cls.name] = cls
    return cls


class UnknownTeacherError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def make_teacher(name: str, **kwargs: Any) -> Teacher:
    try:
        cls = TEACHERS[name]
    except KeyError:
        raise UnknownTeacherError(
            f"unknown teacher {name!r}; known: {', '.join(sorted(TEACHERS))}"
        ) from None
    return cls(**kwargs)


# --- the privileged rule teacher --------------------------------------------------------------
PED_RANGE_M = 35.0
PED_STOP_GAP_M = 12.0
NUDGE_MAX_WIDTH_M = 1.0
CUT_RANGE_M = 20.0
CUT_YIELD_GAP_M = 6.0
BRAKE_STOP_GAP_M = 8.0
FOLLOW_RANGE_M = 20.0
LEFT_FREE_BEHIND_M = 3.0
LEFT_FREE_AHEAD_M = 25.0


def left_lane_looks_free(scene: Scene) -> bool:
    if scene.left_lane is None:
        return False
    for a in scene.agents:
        if a.lane_offset == 1 and -LEFT_FREE_BEHIND_M <= a.ds_m <= LEFT_FREE_AHEAD_M:
            return False
    return True


def _crossing_ped(scene: Scene) -> AgentRel | None:
    half = scene.ego_lane_width_m / 2.0 + 1.0
    peds = [
        a
        for a in scene.agents
        if a.cls == "pedestrian"
        and a.phase in CROSSING_PHASES
        and -1.0 < a.gap_m < PED_RANGE_M
        and (a.in_path or (abs(a.dd_m) < half + 2.5 and a.dd_m * a.v_lat_mps < 0))
    ]
    return min(peds, key=lambda a: a.gap_m) if peds else None


def rule_strategy(scene: Scene) -> tuple[Strategy, str]:
    """The privileged teacher's rules (module docstring) on one scene."""
    ped = _crossing_ped(scene)
    if ped is not None:
        if ped.gap_m < PED_STOP_GAP_M:
            return Strategy.STOP, "1:pedestrian-near"
        return Strategy.YIELD, "1:pedestrian-far"
    ahead = scene.ahead_in_path(PED_RANGE_M)
    static = [a for a in ahead if a.cls == "unknown" and a.behaviour == "static"]
    if static:
        if static[0].width_m <= NUDGE_MAX_WIDTH_M:
            return Strategy.NUDGE, "2:obstacle-narrow"
        if left_lane_looks_free(scene):
            return Strategy.OVERTAKE, "2:obstacle-overtake"
        return Strategy.STOP, "2:obstacle-blocked"
    cutters = [
        a
        for a in scene.agents
        if a.behaviour == "cut_in"
        and a.phase in CUT_PHASES
        and -1.0 < a.gap_m < CUT_RANGE_M
        and (a.in_path or a.lane_offset in (1, -1))
    ]
    if cutters:
        c = min(cutters, key=lambda a: a.gap_m)
        if c.gap_m < CUT_YIELD_GAP_M:
            return Strategy.YIELD, "3:cut-in-near"
        return Strategy.FOLLOW, "3:cut-in-far"
    braking = [a for a in ahead if a.behaviour == "hard_brake" and a.phase in BRAKING_PHASES]
    if braking:
        if left_lane_looks_free(scene):
            return Strategy.OVERTAKE, "4:brake-overtake"
        if braking[0].gap_m < BRAKE_STOP_GAP_M:
            return Strategy.STOP, "4:brake-near"
        return Strategy.FOLLOW, "4:brake-far"
    slow = [a for a in ahead if a.behaviour == "slow_traffic"]
    if slow:
        if left_lane_looks_free(scene):
            return Strategy.OVERTAKE, "5:slow-overtake"
        return Strategy.FOLLOW, "5:slow-follow"
    if scene.ahead_in_path(FOLLOW_RANGE_M):
        return Strategy.FOLLOW, "6:lead"
    return Strategy.CRUISE, "6:free"


@register
class PrivilegedTeacher(Teacher):
    """Rule teacher on the ground-truth scene (see the module docstring)."""

    name = "privileged"

    def propose(self, keyframe: Any) -> Proposal:
        import time

        t0 = time.perf_counter()
        strategy, rule = rule_strategy(keyframe.scene)
        return Proposal(strategy, rule, (time.perf_counter() - t0) * 1000.0)


# --- the cloud teacher (strategy service's teacher backend) -----------------------------------
@register
class CloudTeacher(Teacher):
    """The strategy service's ``teacher`` backend, driven from a private event loop.

    Settings come from :class:`services.strategy.config.StrategySettings` (environment
    ``EAMP_STRATEGY_TEACHER__PROVIDER``, ``__BASE_URL``, ``__MODEL``, ``__API_KEY``); pass
    ``settings`` to override. The API key is never logged.
    """

    name = "cloud"

    def __init__(self, settings: Any = None) -> None:
        import asyncio

        import httpx

        from services.strategy.backends import BackendContext, backend_class
        from services.strategy.config import StrategySettings

        self.settings = settings or StrategySettings(bus=False)
        self._loop = asyncio.new_event_loop()
        self._http = httpx.AsyncClient()
        cls = backend_class("teacher")
        self.backend = cls(BackendContext(settings=self.settings, http=self._http))
        self._loop.run_until_complete(self.backend.load())

    def propose(self, keyframe: Any) -> Proposal:
        import time

        from services.strategy.backends import StrategyInput
        from services.strategy.images import decode_image

        frames = [decode_image(j, "clip") for j in keyframe.clip_jpeg]
        front = decode_image(keyframe.front_jpeg, "image")
        inp = StrategyInput(
            image=front,
            ego=keyframe.ego,
            clip=tuple(reversed(frames)),  # newest first, as the service passes it
            description=keyframe.description,
        )
        t0 = time.perf_counter()
        ans = self._loop.run_until_complete(self.backend.decide(inp))
        return Proposal(ans.strategy, f"cloud:{ans.model}", (time.perf_counter() - t0) * 1000.0)

    def close(self) -> None:
        self._loop.run_until_complete(self._http.aclose())
        self._loop.run_until_complete(self.backend.close())
        self._loop.close()
