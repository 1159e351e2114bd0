"""JPEG bytes of an image: the camera's frames on the bus, the clips a VLM is sent and the
bench's test frames all encode the same way (Pillow's baseline JPEG at the caller's quality)."""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    from PIL import Image


def encode_jpeg(image: Image.Image | np.ndarray, quality: int) -> bytes:
    """``image`` (a Pillow image, or an H x W x 3 uint8 array) as RGB JPEG bytes."""
    from PIL import Image

    pil = image if isinstance(image, Image.Image) else Image.fromarray(image)
    buf = io.BytesIO()
    (pil if pil.mode == "RGB" else pil.convert("RGB")).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
