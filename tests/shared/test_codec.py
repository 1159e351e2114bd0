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


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("speed_mps", "4.2"),  # a number as text
        ("speed_mps", False),  # a flag for a number
        ("tick", 5.0),  # a float for a count
        ("tick", "5"),
        ("tick", True),
    ],
)
def test_a_number_of_another_type_is_rejected_naming_the_field(field: str, value: object) -> None:
    """Lax validation would take these as 4.2, 0.0 and 5: a publisher's bug passing as data."""
    data = msgpack.packb({**ego().model_dump(), field: value}, use_bin_type=True)
    with pytest.raises(DecodeError, match=field):
        decode(data, m.EgoState)


def test_a_flag_must_be_a_boolean_and_an_integer_float_is_still_a_float() -> None:
    import numpy as np

    (ev,) = [s for s in samples() if isinstance(s, m.TriggerEvent)]
    data = msgpack.packb({**ev.model_dump(mode="json"), "filtered": 1}, use_bin_type=True)
    with pytest.raises(DecodeError, match="filtered"):
        decode(data, m.TriggerEvent)
    sent = msgpack.packb({**ego().model_dump(), "speed_mps": 3, "x_m": 0}, use_bin_type=True)
    assert decode(sent, m.EgoState).speed_mps == 3.0  # (a hand-written 3 for 3.0)
    # built in-process from arrays, as the world does: numpy scalars are their numbers
    obj = m.TrackedObject(
        id=np.int64(7), cls="car", x_m=np.float32(1.5), y_m=0.0, yaw_rad=0.0, vx_mps=0.0,
        vy_mps=0.0, length_m=4.5, width_m=1.8, confidence=np.float64(0.9),
    )  # fmt: skip
    assert type(obj.id) is int and obj.id == 7 and obj.x_m == 1.5
    flag = m.TriggerEvent.model_validate(
        {**ev.model_dump(), "raw": np.float64(0.7) >= 0.5, "filtered": np.bool_(False)}
    )
    assert flag.raw is True and flag.filtered is False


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


@pytest.mark.parametrize(
    ("payload", "tick"),
    [
        (msgpack.packb({"tick": 4, "objects": [{"id": 1}]}), 4),  # the wrong shape, its tick
        (b"\x00not msgpack", None),
        (msgpack.packb([1, 2]), None),  # not a map
        (msgpack.packb({"tick": "4"}), None),
        (msgpack.packb({"tick": True}), None),
        (msgpack.packb({"tick": -1}), None),
        (msgpack.packb({1: 2}), None),  # a map with another key type
    ],
)
def test_the_tick_of_a_payload_that_does_not_decode_is_read_where_it_can_be(
    payload: bytes, tick: int | None
) -> None:
    from shared.codec import payload_tick

    assert payload_tick(payload) == tick
