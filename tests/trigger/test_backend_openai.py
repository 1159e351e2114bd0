"""The openai gate against a real local server speaking the chat-completions API."""

from __future__ import annotations

import logging

import pytest

from services.trigger.backends import UnknownBackendError, build_backend, known_backends
from services.trigger.backends.openai import OpenAIGate
from services.trigger.settings import TriggerSettings
from tests.support.standins import Reply
from tests.trigger.helpers import clip_at

SECRET = "sk-test-do-not-log-1234"


def gate(standin, **kw) -> OpenAIGate:
    s = TriggerSettings(
        backend="openai",
        openai_base_url=standin.base_url,
        openai_model="qwen3-vl-test",
        openai_api_key=SECRET,
        openai_timeout_s=kw.pop("timeout_s", 2.0),
        **kw,
    )
    g = build_backend("openai", s)
    assert isinstance(g, OpenAIGate)
    return g


async def test_good_answer_sends_three_images_and_the_prompt(openai_standin) -> None:
    openai_standin.push(Reply.answer("1: pedestrian steps onto the road"), Reply.answer("0"))
    g = gate(openai_standin)
    try:
        r1 = await g.evaluate(clip_at(10))
        r0 = await g.evaluate(clip_at(20))
    finally:
        await g.aclose()
    assert (r1.bit, r1.description, r1.ok) == (True, "pedestrian steps onto the road", True)
    assert (r0.bit, r0.ok) == (False, True)
    req = openai_standin.requests[0]
    assert req.image_parts == 3
    assert req.model == "qwen3-vl-test"
    assert any("behaving ANOMALOUSLY" in t for t in req.texts)  # the shipped prompt file
    assert req.headers["authorization"] == f"Bearer {SECRET}"
    assert SECRET not in repr(g)


@pytest.mark.parametrize(
    ("reply", "reason"),
    [
        (Reply.error(500), "http_error"),
        (Reply.error(401), "http_error"),
        (Reply.garbage(), "bad_response"),
        (Reply.malformed(), "bad_response"),
        (Reply.answer("Sure! I think there might be something."), "unparseable"),
        (Reply.answer("1"), "unparseable"),
    ],
)
async def test_errors_and_garbage_are_zero_counted_and_logged(
    openai_standin, reply, reason, caplog
) -> None:
    openai_standin.push(reply)
    g = gate(openai_standin)
    caplog.set_level(logging.WARNING, logger="eamp.trigger.gate")
    try:
        r = await g.evaluate(clip_at(10))
    finally:
        await g.aclose()
    assert (r.bit, r.ok, r.error) == (False, False, reason)
    assert g.stats[reason] == 1
    assert any(reason in rec.getMessage() for rec in caplog.records)
    assert all(SECRET not in rec.getMessage() for rec in caplog.records)


async def test_a_cut_answer_keeps_its_bit_and_a_cut_json_one_is_unusable(openai_standin) -> None:
    openai_standin.push(Reply.finished("length", "1: a car brakes ha"))
    g = gate(openai_standin, openai_extra_body={"temperature": None, "top_k": 1})
    try:
        r = await g.evaluate(clip_at(10))
    finally:
        await g.aclose()
    assert (r.bit, r.description, r.ok) == (True, "a car brakes ha", True)
    body = openai_standin.requests[0].body
    assert "temperature" not in body and body["top_k"] == 1  # the settings' extra body
    openai_standin.push(Reply.finished("length", '{"anomaly": 1, "descrip'))
    g = gate(openai_standin, openai_json_schema=True)
    try:
        r = await g.evaluate(clip_at(10))
    finally:
        await g.aclose()
    assert (r.bit, r.ok, r.error) == (False, False, "bad_response")
    body = openai_standin.requests[1].body
    assert body["max_tokens"] >= 96  # room for the JSON keys
    assert "maxLength" not in str(body["response_format"])  # strict mode refuses it


async def test_timeout_is_zero_and_the_next_call_works(openai_standin) -> None:
    openai_standin.push(Reply.hang(), Reply.answer("1: car cuts in"))
    g = gate(openai_standin, timeout_s=2.0)  # the second call must fit in it, under load too
    try:
        r = await g.evaluate(clip_at(10))
        r2 = await g.evaluate(clip_at(11))
    finally:
        await g.aclose()
    assert (r.bit, r.error) == (False, "timeout")
    assert g.stats["timeout"] == 1
    assert (r2.bit, r2.description) == (True, "car cuts in")


async def test_unreachable_server_is_zero(openai_standin) -> None:
    s = TriggerSettings(openai_base_url="http://127.0.0.1:9/v1", openai_timeout_s=0.5)
    g = build_backend("openai", s)
    try:
        r = await g.evaluate(clip_at(10))
    finally:
        await g.aclose()
    assert not r.bit and not r.ok and r.error in {"connection_error", "timeout"}


def test_unknown_backend_lists_the_known() -> None:
    with pytest.raises(UnknownBackendError, match=r"compact.*hf-vlm.*openai"):
        build_backend("gpt-magic", TriggerSettings())
    assert {"compact", "hf-vlm", "openai"} <= set(known_backends())
