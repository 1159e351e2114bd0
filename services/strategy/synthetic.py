"""Seeded synthetic (image, ego, strategy) samples for tests and the bench.

Not a dataset: a learnable toy task (a coloured block whose place and colour decide the
strategy) so a real student can be trained in seconds where no distilled data exists yet.
"""

from __future__ import annotations

import random
from typing import TYPE_CHECKING

from PIL import Image, ImageDraw

from shared.messages import STRATEGIES, EgoState

if TYPE_CHECKING:
    from services.strategy.student import StudentSample

_COLOURS = [
    (220, 40, 40),
    (40, 200, 60),
    (40, 80, 230),
    (230, 200, 40),
    (200, 60, 200),
    (40, 200, 210),
]


def synthetic_image(
    strategy_index: int, rng: random.Random, size: tuple[int, int] = (128, 96)
) -> Image.Image:
    """A grey road scene with one block; strategy i puts colour i in column band i."""
    w, h = size
    img = Image.new("RGB", size, (90 + rng.randint(-10, 10),) * 3)
    draw = ImageDraw.Draw(img)
    band = w / len(STRATEGIES)
    x0 = int(band * strategy_index + rng.uniform(0, band * 0.3))
    y0 = int(rng.uniform(h * 0.3, h * 0.6))
    draw.rectangle([x0, y0, x0 + int(band * 0.6), y0 + h // 4], fill=_COLOURS[strategy_index])
    return img


def synthetic_samples(
    n: int, seed: int = 0, size: tuple[int, int] = (128, 96)
) -> list[StudentSample]:
    """``n`` StudentSample objects, classes balanced, deterministic for a seed."""
    from services.strategy.student import StudentSample

    rng = random.Random(seed)
    out = []
    for i in range(n):
        k = i % len(STRATEGIES)
        ego = EgoState(
            sim_time_s=0.05 * i,
            tick=i,
            x_m=0.0,
            y_m=0.0,
            yaw_rad=0.0,
            speed_mps=rng.uniform(0.0, 8.0),
        )
        out.append(StudentSample(synthetic_image(k, rng, size), ego, STRATEGIES[k]))
    return out
