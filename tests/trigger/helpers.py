"""Hand-made inputs for trigger tests: frames, objects, clips."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from services.trigger.clip import Clip, ClipBuilder, decode_frame
from shared.messages import CameraFrame, EgoState, ObjectClass, ObjectList, TrackedObject

DT_S = 0.05


def jpeg_frame(tick: int, shade: int = 100, width: int = 64, height: int = 48) -> CameraFrame:
    rgb = np.full((height, width, 3), shade % 256, dtype=np.uint8)
    rgb[:, : width // 2, 0] = (shade * 3) % 256
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return CameraFrame(
        sim_time_s=tick * DT_S,
        tick=tick,
        encoding="jpeg",
        width=width,
        height=height,
        data=buf.getvalue(),
    )


def obj(oid: int, confidence: float = 0.95, x_m: float = 10.0, cls=ObjectClass.CAR):
    return TrackedObject(
        id=oid,
        cls=cls,
        x_m=x_m,
        y_m=0.0,
        yaw_rad=0.0,
        vx_mps=3.0,
        vy_mps=0.0,
        length_m=4.0,
        width_m=1.8,
        confidence=confidence,
    )


def objects(tick: int, *objs: TrackedObject) -> ObjectList:
    return ObjectList(sim_time_s=tick * DT_S, tick=tick, objects=list(objs))


def ego(tick: int) -> EgoState:
    return EgoState(sim_time_s=tick * DT_S, tick=tick, x_m=0.0, y_m=0.0, yaw_rad=0.0, speed_mps=2.0)


def clip_at(tick: int, *objs: TrackedObject) -> Clip:
    b = ClipBuilder(stride_ticks=1)
    for t in range(max(0, tick - 2), tick + 1):
        b.add_frame(decode_frame(jpeg_frame(t)))
        b.add_objects(objects(t, *objs))
        b.add_ego(ego(t))
    c = b.clip(tick, tick * DT_S)
    assert c is not None
    return c
