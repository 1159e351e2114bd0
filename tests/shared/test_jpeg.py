"""One JPEG encoder serves the camera, the trigger's clips, the teacher and the benches."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from shared.jpeg import encode_jpeg


def _pixels() -> np.ndarray:
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:48, 0:64]
    img = np.stack([x * 4, y * 5, (x + y) % 32 * 8], -1) + rng.integers(0, 16, (48, 64, 3))
    return img.clip(0, 255).astype(np.uint8)


def test_an_array_and_its_image_give_the_same_bytes_which_decode_close_to_it() -> None:
    px = _pixels()
    data = encode_jpeg(px, 90)
    assert data == encode_jpeg(Image.fromarray(px), 90)
    with Image.open(io.BytesIO(data)) as im:
        assert im.format == "JPEG" and im.mode == "RGB" and im.size == (64, 48)
        back = np.asarray(im, dtype=np.int16)
    assert np.abs(back - px).mean() < 12  # (lossy, chroma halved: not exact, yet the picture)


def test_quality_is_the_callers_and_other_modes_become_rgb() -> None:
    px = _pixels()
    assert len(encode_jpeg(px, 30)) < len(encode_jpeg(px, 95))
    rgba = Image.fromarray(px).convert("RGBA")  # (PNG input to the teacher, say)
    assert encode_jpeg(rgba, 80) == encode_jpeg(px, 80)
    with Image.open(io.BytesIO(encode_jpeg(Image.fromarray(px[..., 0]), 80))) as im:
        assert im.mode == "RGB"
