"""Inputs of the compact gate: stacked clip pixels and tracked-object features.

Objects are described in the ego frame of the newest clip sample (x forward, y left), so
the features encode *behaviour* (where an agent is relative to the robot, how fast it
moves, how its velocity changed over the clip) and not the map layout. Per object:
class one-hot, confidence, position, velocity, velocity change over the clip (the
acceleration that reveals a hard brake or a sudden start), lateral closing speed, size and
a history flag. The ``MAX_OBJECTS`` nearest objects ahead (x > -5 m) are kept, nearest
first, zero-padded with a mask. Pure numpy.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image

from services.trigger.clip import Clip, Frame
from shared.messages import EgoState, ObjectClass, ObjectList, TrackedObject

MAX_OBJECTS = 8
RANGE_M = 40.0
IMAGE_W = 80
IMAGE_H = 60
CLASSES: tuple[ObjectClass, ...] = tuple(ObjectClass)
OBJ_FEATURES = len(CLASSES) + 13
GLOBAL_FEATURES = 3


def image_stack(
    frames: tuple[Frame, ...], width: int = IMAGE_W, height: int = IMAGE_H
) -> np.ndarray:
    """(3 * 3, H, W) float32 in [0, 1]: the clip's frames, oldest first, downsampled."""
    chans = []
    for f in frames:
        im = f.to_pil()
        if im.size != (width, height):
            im = im.resize((width, height), Image.BILINEAR)
        chans.append(np.asarray(im, dtype=np.float32).transpose(2, 0, 1) / 255.0)
    return np.concatenate(chans, axis=0)


def _to_ego(ego: EgoState | None, x: float, y: float) -> tuple[float, float]:
    if ego is None:
        return x, y
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    dx, dy = x - ego.x_m, y - ego.y_m
    return c * dx + s * dy, -s * dx + c * dy


def _rot(ego: EgoState | None, vx: float, vy: float) -> tuple[float, float]:
    if ego is None:
        return vx, vy
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    return c * vx + s * vy, -s * vx + c * vy


def object_features(
    objects: tuple[ObjectList | None, ...], egos: tuple[EgoState | None, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(MAX_OBJECTS, OBJ_FEATURES) features, (MAX_OBJECTS,) mask, (GLOBAL_FEATURES,) ego."""
    feats = np.zeros((MAX_OBJECTS, OBJ_FEATURES), dtype=np.float32)
    mask = np.zeros((MAX_OBJECTS,), dtype=np.float32)
    glob = np.zeros((GLOBAL_FEATURES,), dtype=np.float32)
    newest = objects[-1] if objects else None
    ego = egos[-1] if egos else None
    old_ego = egos[0] if egos else None
    if ego is not None:
        glob[0] = ego.speed_mps / 10.0
        glob[1] = ego.accel_mps2 / 5.0
    span_s = 0.0
    if newest is not None and objects[0] is not None:
        span_s = max(0.0, newest.sim_time_s - objects[0].sim_time_s)
    glob[2] = span_s
    if newest is None:
        return feats, mask, glob
    history: dict[int, TrackedObject] = {}
    if objects[0] is not None and span_s > 0:
        history = {o.id: o for o in objects[0].objects}
    rows = []
    for o in newest.objects:
        x, y = _to_ego(ego, o.x_m, o.y_m)
        dist = math.hypot(x, y)
        if x < -5.0 or dist > RANGE_M:
            continue
        vx, vy = _rot(ego, o.vx_mps, o.vy_mps)
        ax = ay = 0.0
        has_hist = 0.0
        prev = history.get(o.id)
        if prev is not None:
            pvx, pvy = _rot(old_ego, prev.vx_mps, prev.vy_mps)
            ax, ay = (vx - pvx) / span_s, (vy - pvy) / span_s
            has_hist = 1.0
        closing = -math.copysign(1.0, y) * vy if abs(y) > 1e-3 else 0.0
        onehot = [1.0 if o.cls == c else 0.0 for c in CLASSES]
        row = [
            *onehot,
            o.confidence,
            x / 20.0,
            y / 5.0,
            vx / 10.0,
            vy / 5.0,
            max(-3.0, min(3.0, ax / 5.0)),
            max(-3.0, min(3.0, ay / 5.0)),
            math.hypot(vx, vy) / 10.0,
            closing / 5.0,
            o.length_m / 5.0,
            o.width_m / 5.0,
            dist / RANGE_M,
            has_hist,
        ]
        rows.append((dist, row))
    rows.sort(key=lambda r: r[0])
    for i, (_, row) in enumerate(rows[:MAX_OBJECTS]):
        feats[i] = row
        mask[i] = 1.0
    return feats, mask, glob


def clip_inputs(clip: Clip) -> dict[str, np.ndarray]:
    """Everything the compact model reads from one clip, as numpy arrays."""
    feats, mask, glob = object_features(clip.objects, clip.egos)
    return {"image": image_stack(clip.frames), "objects": feats, "mask": mask, "ego": glob}
