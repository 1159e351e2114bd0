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


def test_an_unparsable_byte_says_why() -> None:
    with pytest.raises(DecodeError) as err:
        decode(b"\xc1", m.EgoState)
    assert str(err.value) != "not msgpack: " and str(err.value).startswith("not msgpack: ")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_a_non_finite_number_is_rejected_where_it_is_nested_too(value: float) -> None:
    """msgpack carries NaN and infinity; they must not reach a solver or a model."""
    data = msgpack.packb({**ego().model_dump(), "x_m": value}, use_bin_type=True)
    with pytest.raises(DecodeError, match="x_m"):
        decode(data, m.EgoState)
    objs = m.ObjectList(sim_time_s=0.0, tick=0).model_dump()
    obj = {
        "id": 1,
        "cls": "car",
        "x_m": 1.0,
        "y_m": value,
        "yaw_rad": 0.0,
        "vx_mps": 0.0,
        "vy_mps": 0.0,
        "length_m": 4.0,
        "width_m": 1.8,
        "confidence": 0.9,
    }
    data = msgpack.packb({**objs, "objects": [obj]}, use_bin_type=True)
    with pytest.raises(DecodeError, match="y_m"):
        decode(data, m.ObjectList)


@pytest.mark.parametrize("field", ["wheelbase_m", "length_m", "width_m"])
def test_an_ego_body_has_a_size(field: str) -> None:
    """A zero wheelbase divided the controller's every step by zero (an emergency stop for
    good); the message is refused instead."""
    data = msgpack.packb({**ego().model_dump(), field: 0.0}, use_bin_type=True)
    with pytest.raises(DecodeError, match=field):
        decode(data, m.EgoState)


def test_a_route_without_two_distinct_points_is_rejected() -> None:
    """The controller cannot follow a point: the route is dropped at the bus, not in a solve."""
    pt = {"x_m": 3.0, "y_m": 4.0, "left_bound_m": 2.0, "right_bound_m": 2.0, "speed_limit_mps": 5.0}
    with pytest.raises(ValueError, match="two distinct points"):
        m.Route(sim_time_s=0.0, route_id="r", lane_width_m=3.5, points=[pt, pt, pt])
    ok = m.Route(
        sim_time_s=0.0, route_id="r", lane_width_m=3.5, points=[pt, pt, {**pt, "x_m": 3.5}]
    )
    assert len(ok.points) == 3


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
