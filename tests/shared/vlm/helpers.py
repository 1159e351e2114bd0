"""Helpers for the VLM tests."""

from __future__ import annotations

import numpy as np
from PIL import Image


def frames(n: int = 3, size: tuple[int, int] = (128, 96), seed: int = 0) -> list[Image.Image]:
    rng = np.random.default_rng(seed)
    w, h = size
    return [Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for _ in range(n)]
