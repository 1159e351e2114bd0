"""Temporal filter (eq. 7-8), schedule, clip builder and latency profile on hand-made input."""

from __future__ import annotations

import pytest

from services.trigger.clip import ClipBuilder, FrameError, decode_frame
from services.trigger.filter import TemporalFilter
from services.trigger.latency import LatencyProfile
from services.trigger.schedule import EvalSchedule
from shared.messages import CameraFrame
from tests.trigger.helpers import jpeg_frame, objects


def run(f: TemporalFilter, raw: str) -> str:
    return "".join("1" if f.update(c == "1") else "0" for c in raw)


@pytest.mark.parametrize(
    ("k", "m", "raw", "expected"),
    [
        (1, 1, "0110100", "0110100"),  # K=m=1: no filtering
        (3, 2, "0100000", "0000000"),  # a lone spike is rejected
        (3, 2, "0110000", "0011000"),  # two in a row: on at the 2nd, off when 1 of 3 left
        (3, 2, "1010100", "0010100"),  # alternating: on only when 2 of the last 3 are hits
        (3, 3, "1101111", "0000011"),  # m = K needs K consecutive hits
        (5, 3, "1110011", "0011111"),  # wider window holds through a 2-bit gap
        (2, 1, "1000100", "1100110"),  # m=1 of K=2 extends each hit by one evaluation
    ],
)
def test_m_of_k(k: int, m: int, raw: str, expected: str) -> None:
    assert run(TemporalFilter(k, m), raw) == expected


def test_hold_between_evaluations_and_reset() -> None:
    f = TemporalFilter(3, 2)
    f.update(True)
    f.update(True)
    assert f.value is True  # zero-order hold: the value stays until the next update
    assert f.value is True
    assert f.window() == (True, True)
    f.reset()
    assert f.value is False and f.window() == ()
    assert f.update(True) is False


@pytest.mark.parametrize(("k", "m"), [(0, 1), (3, 0), (3, 4)])
def test_bad_k_m(k: int, m: int) -> None:
    with pytest.raises(ValueError, match=r"K|m"):
        TemporalFilter(k, m)


def test_schedule_never_faster_than_rate() -> None:
    s = EvalSchedule(rate_hz=3.0)
    due = [t for t in range(60) if s.due(t * 0.05)]
    assert due == list(range(0, 60, 7))  # 20 Hz ticks, 3 Hz max: every 7th tick
    s.reset()
    assert s.due(10.0)
    s2 = EvalSchedule(rate_hz=20.0)
    assert all(s2.due(t * 0.05) for t in range(10))


def test_clip_has_three_frames_with_stride_and_fills_gaps() -> None:
    b = ClipBuilder(stride_ticks=3)
    assert b.clip(0, 0.0) is None
    for t in range(0, 10):
        if t == 4:
            continue  # a dropped frame
        b.add_frame(decode_frame(jpeg_frame(t, shade=10 * t)))
        b.add_objects(objects(t))
    c = b.clip(9, 0.45)
    assert c is not None
    assert [f.tick for f in c.frames] == [3, 6, 9]  # oldest first
    c = b.clip(7, 0.35)
    assert [f.tick for f in c.frames] == [1, 3, 7]  # tick 4 missing: nearest older (3)
    early = b.clip(1, 0.05)
    assert [f.tick for f in early.frames] == [0, 0, 1]  # start of episode: oldest repeated
    assert [o.tick for o in early.objects] == [0, 0, 1]
    assert b.has(3, "frame") and b.has(3, "objects") and not b.has(3, "ego")
    assert not b.has(4, "frame") and not b.has(4, "objects")  # the dropped tick


def test_corrupt_jpeg_is_a_frame_error() -> None:
    good = jpeg_frame(0)
    bad = CameraFrame(**{**good.model_dump(), "data": b"\xff\xd8 not a jpeg"})
    with pytest.raises(FrameError, match="tick 0"):
        decode_frame(bad)
    short = CameraFrame(**{**good.model_dump(), "encoding": "rgb8", "data": b"\x00" * 10})
    with pytest.raises(FrameError, match="rgb8"):
        decode_frame(short)
    assert decode_frame(good).rgb.shape == (48, 64, 3)


def test_latency_profiles() -> None:
    assert LatencyProfile.parse("paper").latency_ms(12.0) == 333.0
    assert LatencyProfile.parse("measured").latency_ms(12.5) == 12.5
    p = LatencyProfile.parse("250")
    assert p.latency_ms(1.0) == 250.0
    assert p.effective_time_s(10.0, 1.0) == pytest.approx(10.25)
    with pytest.raises(ValueError, match="measured"):
        LatencyProfile.parse("fast")
