"""Clips of the 3 most recent frames (paper eq. 5: I_c, I_{c-1}, I_{c-2}).

The builder keeps a short per-tick history of decoded camera frames, tracked objects and
ego states. A clip is taken at an evaluation tick: the newest sample and the ones
``stride_ticks`` and ``2 * stride_ticks`` earlier (stride 1: three consecutive frames;
the default 3 spans 0.3 s at 20 Hz, enough for motion to show). A missing tick (a dropped
frame, a skipped realtime tick, the start of an episode) is filled with the nearest older
sample, so a clip always has 3 frames once one frame exists. Frames are in time order,
oldest first. Pure: no I/O beyond JPEG decoding with Pillow.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

from shared.jpeg import encode_jpeg
from shared.messages import CameraFrame, EgoState, ObjectList

CLIP_LEN = 3


class FrameError(ValueError):
    """A camera frame whose image data cannot be decoded."""


class Frame:
    """One camera frame. A JPEG frame keeps its bytes and is decoded on the first use of
    ``rgb`` (a 20 Hz stream feeds a 3 Hz gate: most frames are never in a clip), so the
    pixels are exactly those an eager decode gives, only fewer frames pay for it."""

    __slots__ = ("_rgb", "jpeg", "sim_time_s", "tick")

    def __init__(
        self, tick: int, sim_time_s: float, rgb: np.ndarray | None = None, jpeg: bytes | None = None
    ) -> None:
        if rgb is None and jpeg is None:
            raise ValueError("a Frame needs pixels or JPEG bytes")
        self.tick = tick
        self.sim_time_s = sim_time_s
        self.jpeg = jpeg  # the original bytes when the frame travelled as JPEG
        self._rgb = rgb

    @property
    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8; FrameError if lazily held JPEG bytes do not decode."""
        if self._rgb is None:
            self._rgb = _decode_jpeg(self.jpeg or b"", self.tick)
        return self._rgb

    @property
    def decoded(self) -> bool:
        return self._rgb is not None

    def __repr__(self) -> str:
        return f"Frame(tick={self.tick}, sim_time_s={self.sim_time_s}, decoded={self.decoded})"

    def to_pil(self) -> Image.Image:
        return Image.fromarray(self.rgb, mode="RGB")

    def to_jpeg(self, quality: int = 85) -> bytes:
        if self.jpeg is not None:
            return self.jpeg
        return encode_jpeg(self.rgb, quality)


def _decode_jpeg(data: bytes, tick: int) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except Exception as exc:  # Pillow raises several types for corrupt data
        raise FrameError(f"jpeg frame tick {tick} does not decode: {exc}") from exc


def decode_frame(msg: CameraFrame, lazy: bool = False) -> Frame:
    """Decode a CameraFrame (jpeg or rgb8) into RGB pixels; FrameError when impossible.

    ``lazy``: a JPEG is only checked for its start and end markers now (garbage and
    truncated data are refused at once, in microseconds) and its pixels are decoded on the
    first use of ``Frame.rgb`` (~0.3 ms), which raises FrameError if the body is corrupt.
    """
    if msg.encoding == "rgb8":
        expected = msg.width * msg.height * 3
        if len(msg.data) != expected:
            raise FrameError(
                f"rgb8 frame tick {msg.tick}: {len(msg.data)} bytes, expected {expected} "
                f"for {msg.width}x{msg.height}"
            )
        rgb = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.width, 3)
        return Frame(msg.tick, msg.sim_time_s, rgb.copy())
    data = bytes(msg.data)
    if not lazy:
        return Frame(msg.tick, msg.sim_time_s, _decode_jpeg(data, msg.tick), jpeg=data)
    if not (data[:3] == b"\xff\xd8\xff" and data[-2:] == b"\xff\xd9"):
        raise FrameError(f"jpeg frame tick {msg.tick} does not decode: no JPEG start/end marker")
    return Frame(msg.tick, msg.sim_time_s, jpeg=data)


@dataclass
class Sample:
    tick: int
    sim_time_s: float
    frame: Frame | None = None
    objects: ObjectList | None = None
    ego: EgoState | None = None


@dataclass(frozen=True)
class Clip:
    """What a gate sees at one evaluation: 3 frames (oldest first) and their context."""

    tick: int
    sim_time_s: float
    frames: tuple[Frame, ...]
    objects: tuple[ObjectList | None, ...] = field(default=())
    egos: tuple[EgoState | None, ...] = field(default=())

    @property
    def newest_objects(self) -> ObjectList | None:
        return self.objects[-1] if self.objects else None


class ClipBuilder:
    """Per-tick history and clip assembly; one per episode (call ``reset`` between)."""

    def __init__(self, stride_ticks: int = 3, length: int = CLIP_LEN) -> None:
        if stride_ticks < 1:
            raise ValueError(f"stride_ticks must be >= 1, got {stride_ticks}")
        self.stride_ticks = stride_ticks
        self.length = length
        self._keep = stride_ticks * (length - 1) + 8
        self._samples: dict[int, Sample] = {}

    def _sample(self, tick: int, sim_time_s: float) -> Sample:
        s = self._samples.get(tick)
        if s is None:
            s = self._samples[tick] = Sample(tick, sim_time_s)
            for old in [t for t in self._samples if t < tick - self._keep]:
                del self._samples[old]
        return s

    def add_frame(self, frame: Frame) -> None:
        self._sample(frame.tick, frame.sim_time_s).frame = frame

    def add_objects(self, objects: ObjectList) -> None:
        self._sample(objects.tick, objects.sim_time_s).objects = objects

    def add_ego(self, ego: EgoState) -> None:
        self._sample(ego.tick, ego.sim_time_s).ego = ego

    def drop_frame(self, tick: int) -> None:
        """Forget tick ``tick``'s frame (it turned out not to decode)."""
        s = self._samples.get(tick)
        if s is not None:
            s.frame = None

    def has_frame(self) -> bool:
        return any(s.frame is not None for s in self._samples.values())

    def has(self, tick: int, what: str) -> bool:
        """Whether tick ``tick``'s ``what`` (``frame``, ``objects`` or ``ego``) is stored."""
        s = self._samples.get(tick)
        return s is not None and getattr(s, what) is not None

    def _at_or_before(self, tick: int, attr: str) -> object | None:
        best = None
        for t in sorted(self._samples):
            if t > tick:
                break
            v = getattr(self._samples[t], attr)
            if v is not None:
                best = v
        if best is None:  # nothing that old: the oldest available one
            for t in sorted(self._samples):
                v = getattr(self._samples[t], attr)
                if v is not None:
                    return v
        return best

    def targets(self, tick: int) -> list[int]:
        """The ticks whose samples the clip ending at ``tick`` is made of, oldest first
        (before tick 0 the oldest sample fills in)."""
        return [tick - self.stride_ticks * i for i in reversed(range(self.length))]

    def clip(self, tick: int, sim_time_s: float) -> Clip | None:
        """The clip ending at ``tick``; None before any sample. ``frames`` is empty until
        a frame has arrived (policies without a gate still see the objects)."""
        if not self._samples:
            return None
        targets = self.targets(tick)
        frames = tuple(self._at_or_before(t, "frame") for t in targets) if self.has_frame() else ()
        objects = tuple(self._at_or_before(t, "objects") for t in targets)
        egos = tuple(self._at_or_before(t, "ego") for t in targets)
        return Clip(tick, sim_time_s, frames, objects, egos)  # type: ignore[arg-type]

    def reset(self) -> None:
        self._samples.clear()
