"""Interactive keyframes from ``keyframes`` episodes (Algorithm 2, line 3).

One episode = one scenario seed. The ego approaches with the scripted driver of the trigger
service (pure pursuit, car following, lane change around standing objects: cheap, and the
SMPC is kept for the verification rollouts). The keyframe is taken when the trigger would
fire: ``delay_s`` (drawn per episode) after the first anomaly onset; calm variants (no
anomaly) take it at a drawn time instead. At the keyframe we keep the front image, the
3-frame clip (``clip_stride_ticks`` apart, oldest first), the ego state, the tracked objects,
the privileged scene summary and a full world snapshot.

Difficulty grade (for Fig. 4), from the ground truth at the keyframe: the time to conflict
``t_c`` = gap to the nearest agent in the ego corridor ahead (or the crossing pedestrian) /
max(ego speed, 0.5 m/s): ``hard`` if t_c < 2.5 s, ``medium`` if t_c < 5 s, else ``easy``
(also easy when nothing is in the corridor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from eamp.distill.scene import CROSSING_PHASES, Scene, read_scene
from shared.messages import EgoState, ObjectList

SCENARIO = "keyframes"
CLIP_STRIDE_TICKS = 3
CLIP_LEN = 3
DELAY_S = (0.4, 1.5)
CALM_TIME_S = (2.5, 8.0)
MAX_TIME_S = 18.0
IMAGE_W, IMAGE_H = 320, 240
JPEG_QUALITY = 85

DESCRIPTIONS = {
    "jaywalk": "jaywalk: a pedestrian is crossing the road ahead",
    "cut_in": "cut_in: a vehicle is cutting into the ego lane",
    "hard_brake": "hard_brake: the lead vehicle is braking hard",
    "static_obstacle": "static_obstacle: an unknown object blocks the road ahead",
    "slow_traffic": "slow_traffic: slow dense traffic ahead",
}


@dataclass
class Keyframe:
    """One interactive keyframe: everything needed to label, verify and store it."""

    scenario: str
    seed: int
    tick: int
    time_s: float
    variant: str
    map_kind: str
    event: str  # anomaly kind or "none"
    difficulty: str
    time_to_conflict_s: float | None
    description: str
    ego: EgoState
    objects: ObjectList
    scene: Scene
    front_jpeg: bytes
    clip_jpeg: list[bytes]  # oldest first, the last one is the front image
    snapshot: Any
    world: Any  # the live world (restored for rollouts); not stored
    query_index: int | None = None  # on-policy keyframes: which of the loop's queries


def difficulty_of(scene: Scene) -> tuple[str, float | None]:
    cands = [a.gap_m for a in scene.ahead_in_path(40.0)]
    cands += [
        a.gap_m
        for a in scene.agents
        if a.cls == "pedestrian" and a.phase in CROSSING_PHASES and -1.0 < a.gap_m < 40.0
    ]
    if not cands:
        return "easy", None
    t_c = max(min(cands), 0.0) / max(scene.ego_speed_mps, 0.5)
    grade = "hard" if t_c < 2.5 else "medium" if t_c < 5.0 else "easy"
    return grade, round(t_c, 3)


def jpeg_frame(world: Any, scene: Any = None) -> bytes:
    """The dataset's camera frame of this tick (or of a kept ``scene``)."""
    return world.camera_frame(IMAGE_W, IMAGE_H, JPEG_QUALITY, scene=scene).data


def extract_keyframe(seed: int, scenario: str = SCENARIO) -> Keyframe | None:
    """Drive one episode to its keyframe; None if the episode ends first."""
    from services.trigger.driver import ScriptedDriver
    from services.world import World

    world = World.from_scenario(scenario, seed)
    rng = np.random.default_rng([seed, 0xD157])
    delay_s = float(rng.uniform(*DELAY_S))
    calm_at_s = float(rng.uniform(*CALM_TIME_S))
    driver = ScriptedDriver(world.route())
    target_tick: int | None = None
    frames: dict[int, bytes] = {}
    span = CLIP_STRIDE_TICKS * (CLIP_LEN - 1)
    has_anomaly_agents = any(a.behaviour.anomaly is not None for a in world.instance.agents)
    while not world.done and world.time_s < MAX_TIME_S:
        if target_tick is None:
            onsets = [a.onset_s for a in world.anomalies if a.onset_s is not None]
            if onsets:
                target_tick = round((min(onsets) + delay_s) / world.dt_s)
            elif not has_anomaly_agents and world.time_s >= calm_at_s:
                target_tick = world.tick + span
            if target_tick is not None:
                target_tick = max(target_tick, world.tick, span)
        if target_tick is not None:
            if (
                target_tick - span <= world.tick
                and (target_tick - world.tick) % CLIP_STRIDE_TICKS == 0
            ):
                frames[world.tick] = jpeg_frame(world)
            if world.tick == target_tick:
                break
        ego = world.ego_state()
        v, steer = driver.act(ego, world.perceive())
        world.step(v, steer)
    if target_tick is None or world.tick != target_tick or world.done:
        return None
    clip = [frames[t] for t in sorted(frames)]
    return keyframe_here(world, scenario, seed, clip)


def keyframe_here(
    world: Any,
    scenario: str,
    seed: int,
    clip: list[bytes],
    query_index: int | None = None,
    description: str | None = None,
) -> Keyframe:
    """The keyframe of ``world``'s current tick; ``clip`` ends with this tick's frame (a
    short clip is padded with its oldest frame). ``description``: the trigger's, if one
    asked (default: the ground-truth anomaly kind's)."""
    clip = list(clip)
    while len(clip) < CLIP_LEN:
        clip.insert(0, clip[0])
    scene = read_scene(world)
    grade, t_c = difficulty_of(scene)
    event = scene.anomaly_kind or "none"
    return Keyframe(
        scenario=scenario,
        seed=seed,
        tick=world.tick,
        time_s=world.time_s,
        variant=scene.variant,
        map_kind=scene.map_kind,
        event=event,
        difficulty=grade,
        time_to_conflict_s=t_c,
        description=DESCRIPTIONS.get(event, "") if description is None else description,
        ego=world.ego_state(),
        objects=world.perceive(),
        scene=scene,
        front_jpeg=clip[-1],
        clip_jpeg=clip,
        snapshot=world.snapshot(),
        world=world,
        query_index=query_index,
    )
