"""On-policy keyframes (DAgger): states the closed loop itself reaches, for the teacher to label.

Scripted keyframes (:mod:`eamp.distill.keyframes`) are taken once per episode, at the
trigger's first firing, with the scripted driver at the wheel. The loop asks again later
(refresh edges every ``requery_s`` while the trigger stays on, and kind edges), in states no
scripted keyframe shows: behind a cut-in vehicle that has settled in the lane, beside a slow
platoon after an overtake. Students that imitated the scripted keyframes better did worse in
the loop (docs/distillation.md). DAgger (Ross, Gordon and Bagnell, AISTATS 2011) adds the
states the learner's own policy visits, labelled by the expert.

Here one episode runs EAMP's decision logic in process, with the services' own parts and no
bus: the trigger's :class:`~services.trigger.engine.TriggerEngine` with the PC-SET policy
and the shipped compact gate (paper latency profile), the strategy service's
:class:`~services.strategy.edges.EdgeTracker` (rise, kind and refresh edges), a compact
student answering each edge after the paper's student latency, and the controller's
:class:`~services.controller.switching.SustainedActivation` in front of the SMPC. The
keyframe is the student's ``j``-th question (``j`` drawn per seed from 1..``max_query``, or
the last one after the first if the episode ends sooner; question 0 is what scripted
keyframes already cover). It is labelled exactly as a scripted
keyframe (teacher proposal, physical verification, best feasible strategy): the student only
chooses which states are visited, it never labels.
"""

from __future__ import annotations

import io
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from eamp.distill.keyframes import (
    CLIP_LEN,
    CLIP_STRIDE_TICKS,
    Keyframe,
    jpeg_frame,
    keyframe_here,
)
from shared.messages import EventKind, Strategy


class OnPolicyConfig(BaseModel):
    """How the loop is run while on-policy keyframes are collected (stored in the card)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    requery_s: float = Field(default=3.0, ge=0.0, description="the strategy service's requery_s")
    student_latency_s: float = Field(default=1.701, ge=0.0, description="the paper's student")
    trigger_latency: str = Field(
        default="paper", description="trigger latency: paper (333 ms) or fixed milliseconds"
    )
    hold_s: float = Field(default=3.0, ge=0.0, description="the controller's hold_s")
    max_query: int = Field(default=3, ge=1, le=10, description="keyframe = question 1..max_query")
    control_every: int = Field(default=1, ge=1, le=10, description="world ticks per SMPC solve")
    max_time_s: float = Field(default=40.0, gt=0.0, description="episode cut-off")

    @field_validator("trigger_latency")
    @classmethod
    def _fixed_latency(cls, v: str) -> str:
        """A measured latency would make the visited states depend on the machine."""
        import math

        from services.trigger.latency import LatencyProfile

        profile = LatencyProfile.parse(v)  # raises ValueError with the accepted forms
        if profile.fixed_ms is None or not math.isfinite(profile.fixed_ms):
            raise ValueError(f"must be 'paper' or a finite number of milliseconds, not {v!r}")
        return v


class StudentPolicy:
    """A compact student answering from one world state, as the strategy service would."""

    def __init__(self, checkpoint: str) -> None:
        import torch

        from services.strategy import student as st

        torch.set_num_threads(1)
        self._st = st
        self.loaded = st.load_checkpoint(checkpoint)

    def decide(self, front_jpeg: bytes, world: Any, description: str) -> Strategy:
        from PIL import Image

        with Image.open(io.BytesIO(front_jpeg)) as im:
            image = im.convert("RGB")
        x, e = self._st.preprocess(
            image,
            world.ego_state(),
            self.loaded.config,
            objects=world.perceive(),
            description=description,
        )
        probs = self.loaded.inference.predict_proba(x[None], e[None])[0]
        return Strategy(self._st.CLASSES[int(probs.argmax())])


def make_trigger(config: OnPolicyConfig, gate: str | None = None) -> Any:
    """EAMP's trigger engine (PC-SET, compact gate), built once per worker.

    Every setting that decides which states are visited is given here, so no
    ``EAMP_TRIGGER_*`` variable of the user's shell changes the dataset; the gate
    checkpoint (default: the shipped one) is recorded by its digest in the build config.
    """
    from services.trigger.engine import TriggerEngine
    from services.trigger.policies import build_policy
    from services.trigger.settings import DEFAULT_CHECKPOINT, TriggerSettings

    fields = TriggerSettings.model_fields
    pinned = {
        name: fields[name].default
        for name in ("rate_hz", "clip_stride_ticks", "k", "m", "threshold", "torch_threads")
    }
    s = TriggerSettings(
        policy="pcset",
        backend="compact",
        latency=config.trigger_latency,
        checkpoint=Path(gate) if gate else DEFAULT_CHECKPOINT,
        kinds=list(EventKind),
        **pinned,
    )
    return TriggerEngine(build_policy(s), s.latency_profile(), s.rate_hz, s.clip_stride_ticks)


def clip_ticks(tick: int, kept: list[int], stride: int = CLIP_STRIDE_TICKS) -> list[int]:
    """The clip's ticks among those kept: k - 2*stride, k - stride, k (oldest first; fewer
    early in an episode, padded later)."""
    return [t for t in kept if t <= tick and (tick - t) % stride == 0][-CLIP_LEN:]


def extract_onpolicy_keyframe(
    seed: int,
    scenario: str,
    policy: StudentPolicy,
    trigger: Any,
    mpc: Any,
    config: OnPolicyConfig,
) -> Keyframe | None:
    """Run one episode in the loop until the student's ``j``-th question (or, if the episode
    ends first, its last question after the first); None if it never asks twice."""
    import asyncio

    from services.controller.switching import SustainedActivation
    from services.strategy.edges import EdgeTracker
    from services.trigger.clip import decode_frame
    from services.trigger.dataset import period_ticks
    from services.world import World

    world = World.from_scenario(scenario, seed)
    rng = np.random.default_rng([seed, 0xDA66])
    j = int(rng.integers(1, config.max_query + 1))
    mpc.reset()
    trigger.reset(f"{scenario}:{seed}")
    edges = EdgeTracker(requery_s=config.requery_s, on_kind_change=True)
    act = SustainedActivation(config.hold_s)
    route = world.route()
    stride = trigger.clips.stride_ticks
    period = period_ticks(1.0 / trigger.schedule.period_s, world.dt_s)
    need = {(-i * stride) % period for i in range(CLIP_LEN)}
    scenes: deque[tuple[int, Any]] = deque(maxlen=CLIP_STRIDE_TICKS * (CLIP_LEN - 1) + 1)

    async def run() -> Keyframe | None:
        asked = 0
        cmd = None
        last: Strategy | None = None
        found: Keyframe | None = None  # the latest question >= 1 so far
        k = 0
        while not world.done and world.time_s < config.max_time_s:
            t = world.time_s
            ego, objects = world.ego_state(), world.perceive()
            scenes.append((world.tick, world.camera_scene()))
            trigger.add_ego(ego)
            trigger.add_objects(objects)
            if world.tick % period in need:
                trigger.add_frame(decode_frame(world.camera_frame()))
            for ev in await trigger.step(world.tick, t):
                act.on_trigger(ev)
                edges.observe([ev])
            for edge in edges.due(t):
                if asked >= 1:
                    kept = dict(scenes)
                    clip = [
                        jpeg_frame(world, kept[tk]) for tk in clip_ticks(world.tick, list(kept))
                    ]
                    found = keyframe_here(
                        world, scenario, seed, clip, query_index=asked, description=edge.description
                    )
                    if asked == j:
                        return found
                answer = policy.decide(jpeg_frame(world), world, edge.description)
                act.add_decision(t + config.student_latency_s, answer)
                asked += 1
            strategy = act.update(t).strategy
            if cmd is None or strategy != last or k % config.control_every == 0:
                cmd = mpc.make_step(ego, objects, route, strategy)
                last = strategy
            k += 1
            world.step(cmd.speed_mps, cmd.steer_rad)
        return found  # (its world ran on; every rollout restores the snapshot first)

    return asyncio.run(run())
