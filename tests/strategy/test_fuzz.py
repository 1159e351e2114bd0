"""Property-based fuzz of the POST /v1/strategy body on real uvicorn: never a 5xx."""

from __future__ import annotations

import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.strategy.conftest import ego_json, jpeg_b64

VALID_IMAGE = jpeg_b64(1)
json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
)
json_any = st.recursive(
    json_leaf,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
ego_like = st.fixed_dictionaries(
    {k: st.one_of(st.just(v), json_leaf) for k, v in ego_json().items()},
    optional={"steer_rad": json_any, "extra": json_any},
)
image_like = st.one_of(
    st.just(VALID_IMAGE),
    st.text(max_size=40),
    st.binary(max_size=40).map(lambda b: b.hex()),
    st.just(VALID_IMAGE[:-8]),
    st.just("data:image/png;base64," + VALID_IMAGE),
    json_leaf,
)
body_like = st.fixed_dictionaries(
    {},
    optional={
        "image_b64": image_like,
        "clip_b64": st.one_of(st.lists(image_like, max_size=4), json_any),
        "ego": st.one_of(ego_like, json_any),
        "description": st.one_of(st.text(max_size=50), json_leaf),
        "backend": st.one_of(
            st.sampled_from(["compact", "teacher", "hf-lora", "COMPACT", ""]), json_leaf
        ),
        "junk": json_any,
    },
)


@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck))
@given(payload=st.one_of(body_like, json_any))
def test_request_fuzz_never_5xx(student_client, payload):
    raw = json.dumps(payload)  # NaN/Infinity tokens included: Python clients send them
    r = student_client.post(
        "/v1/strategy", content=raw, headers={"content-type": "application/json"}
    )
    assert r.status_code < 500, (payload, r.status_code, r.text)
    assert r.status_code in (200, 400, 422, 503), r.text
    assert isinstance(r.json()["detail" if r.status_code != 200 else "strategy"], str)


@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
@given(raw=st.binary(max_size=200))
def test_raw_bytes_fuzz_never_5xx(student_client, raw):
    r = student_client.post(
        "/v1/strategy", content=raw, headers={"content-type": "application/json"}
    )
    assert r.status_code < 500, (raw, r.text)
