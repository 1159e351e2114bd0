"""Image intake: base64 / camera frames -> validated PIL images (pure: no I/O libraries).

One place decides what an acceptable image is, so REST, the bus and the bench agree and a
bad image is refused with a message that says exactly what is wrong.
"""

from __future__ import annotations

import base64
import binascii
import io
from collections.abc import Sequence
from dataclasses import dataclass

from PIL import Image, UnidentifiedImageError

import shared.jpeg
from shared.messages import CameraFrame

ACCEPTED_FORMATS = ("JPEG", "PNG")


class ImageError(ValueError):
    """An image that cannot be used; the message names the field and the problem."""


@dataclass(frozen=True)
class SizeLimits:
    """Accepted image sizes in pixels (both sides, inclusive) and shapes.

    ``max_aspect``: the longer side over the shorter. No camera frame is a strip, and
    Qwen's image processor refuses one over 200: refused here, it is the client's 400, not
    a backend failure.
    """

    min_px: int = 16
    max_px: int = 4096
    max_aspect: float = 200.0


@dataclass(frozen=True)
class DecodedImage:
    """An RGB image with the encoded bytes it came from (teachers receive the bytes)."""

    image: Image.Image
    data: bytes
    mime: str

    @property
    def size(self) -> tuple[int, int]:
        return self.image.size


def decode_b64(text: str, field: str) -> bytes:
    """Strict base64 (a ``data:image/...;base64,`` prefix is accepted)."""
    if not isinstance(text, str) or not text:
        raise ImageError(f"{field}: empty; expected base64 of a JPEG or PNG image")
    if text.startswith("data:"):
        _, sep, text = text.partition(",")
        if not sep:
            raise ImageError(f"{field}: data URL without a ',' before the base64 payload")
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ImageError(f"{field}: not valid base64 ({exc})") from exc


def decode_image(data: bytes, field: str, limits: SizeLimits = SizeLimits()) -> DecodedImage:
    """Decode JPEG/PNG bytes into RGB and check the size."""
    try:
        img = Image.open(io.BytesIO(data))
        fmt = img.format
        if fmt not in ACCEPTED_FORMATS:
            raise ImageError(
                f"{field}: format {fmt or 'unknown'} is not accepted; send JPEG or PNG"
            )
        w, h = img.size
        _check_size(field, w, h, limits)
        img = img.convert("RGB")  # forces the full decode: truncated data fails here
    except ImageError:
        raise
    except UnidentifiedImageError as exc:  # its text names a BytesIO object, not the bytes
        head = data[:8].hex(" ")
        raise ImageError(
            f"{field}: not a JPEG or PNG image (no known image format; first bytes {head})"
        ) from exc
    except (OSError, ValueError, SyntaxError) as exc:
        raise ImageError(f"{field}: not a decodable JPEG or PNG image ({exc})") from exc
    except Image.DecompressionBombError as exc:
        raise ImageError(f"{field}: image too large to decode ({exc})") from exc
    return DecodedImage(image=img, data=data, mime="image/jpeg" if fmt == "JPEG" else "image/png")


def _check_size(field: str, w: int, h: int, limits: SizeLimits) -> None:
    if not (limits.min_px <= w <= limits.max_px and limits.min_px <= h <= limits.max_px):
        raise ImageError(
            f"{field}: wrong size {w}x{h}; each side must be within "
            f"{limits.min_px}..{limits.max_px} px"
        )
    if max(w, h) > limits.max_aspect * min(w, h):
        raise ImageError(
            f"{field}: {w}x{h} is a strip ({max(w, h) / min(w, h):.0f}:1); the longer side may "
            f"be at most {limits.max_aspect:.0f} times the shorter"
        )


def decode_frame(frame: CameraFrame, field: str, limits: SizeLimits = SizeLimits()) -> DecodedImage:
    """A bus camera frame (JPEG or raw rgb8) as a decoded image."""
    if frame.encoding == "rgb8":
        _check_size(field, frame.width, frame.height, limits)
        expected = frame.width * frame.height * 3
        if len(frame.data) != expected:
            raise ImageError(
                f"{field}: rgb8 frame has {len(frame.data)} bytes, expected "
                f"{expected} for {frame.width}x{frame.height}"
            )
        img = Image.frombytes("RGB", (frame.width, frame.height), frame.data)
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        return DecodedImage(image=img, data=buf.getvalue(), mime="image/png")
    out = decode_image(frame.data, field, limits)
    if out.size != (frame.width, frame.height):
        raise ImageError(
            f"{field}: frame says {frame.width}x{frame.height} but the JPEG is "
            f"{out.size[0]}x{out.size[1]}"
        )
    return out


def check_clip(front: DecodedImage, clip: Sequence[DecodedImage], field: str = "clip") -> None:
    """Clip frames must match the front image's size (they are one camera's frames)."""
    for i, frame in enumerate(clip):
        if frame.size != front.size:
            raise ImageError(
                f"{field}[{i}]: wrong size {frame.size[0]}x{frame.size[1]}; the clip must "
                f"match the front image ({front.size[0]}x{front.size[1]})"
            )


def encode_jpeg(img: Image.Image, quality: int = 90) -> bytes:
    """JPEG bytes of an image at the quality the strategy's tests and bench send."""
    return shared.jpeg.encode_jpeg(img, quality)
