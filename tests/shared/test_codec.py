"""Codec: every message survives encode/decode; bad payloads raise a clear DecodeError."""

from __future__ import annotations

import msgpack
import pytest

from shared import messages as m
from shared.codec import DecodeError, DropCounter, decode, encode
from tests.shared.samples import ego, samples


@pytest.mark.parametrize("msg", samples(), ids=lambda s: type(s).__name__)
def test_round_trip(msg: m.Message) -> None:
    assert decode(encode(msg), type(msg)) == msg


def test_every_message_type_has_a_sample() -> None:
    assert {type(s) for s in samples()} == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("ticks", [[], [-1], list(range(9))])
def test_a_camera_request_names_what_is_wrong(ticks: list[int]) -> None:
    with pytest.raises(ValueError, match="ticks"):
        m.CameraRequest(sim_time_s=0.0, ticks=ticks)


def test_bytes_travel_as_msgpack_bin_not_base64() -> None:
    frame = samples()[0]
    raw = msgpack.unpackb(encode(frame), raw=False)
    assert isinstance(raw["data"], bytes)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1", "not msgpack"),
        (msgpack.packb([1, 2, 3]), "expected a map"),
        (msgpack.packb({"sim_time_s": 0.0}), "invalid eamp.EgoState"),
        (encode(ego()).replace(b"speed_mps", b"speed_mpx"), "invalid eamp.EgoState"),
    ],
)
def test_bad_payloads(payload: bytes, reason: str) -> None:
    with pytest.raises(DecodeError, match=reason):
        decode(payload, m.EgoState)


def test_unknown_field_rejected() -> None:
    data = msgpack.packb({**ego().model_dump(), "surprise": 1}, use_bin_type=True)
    with pytest.raises(DecodeError, match="surprise"):
        decode(data, m.EgoState)


def test_wrong_schema_version_rejected() -> None:
    data = msgpack.packb({**ego().model_dump(), "schema_version": 2}, use_bin_type=True)
    with pytest.raises(DecodeError, match="schema_version"):
        decode(data, m.EgoState)


def test_drop_counter_rate_limits_logging(caplog) -> None:
    now = [0.0]
    drops = DropCounter(log_interval_s=1.0, clock=lambda: now[0])
    with caplog.at_level("WARNING", logger="eamp.codec"):
        for _ in range(5):
            drops.drop("a", "bad")
        now[0] = 1.5
        drops.drop("a", "bad")
        drops.drop("b", "bad")
    assert drops.counts == {"a": 6, "b": 1}
    assert len(caplog.records) == 3
