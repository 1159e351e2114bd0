"""The teacher proxy against local servers speaking the Gemini and OpenAI APIs, with slow,
failing and garbage-answering ones, and the fallback policies."""

from __future__ import annotations

import json
import logging

import pytest

from services.strategy.config import TeacherSettings
from shared.messages import STRATEGIES
from tests.strategy.conftest import body, jpeg_b64
from tests.support.standins import Reply

KEY = "sk-test-SECRET-4242"
S = [s.value for s in STRATEGIES]


def _answer(strategy: str, confidence: float = 0.9) -> Reply:
    return Reply.answer(
        json.dumps({"strategy": strategy, "confidence": confidence, "rationale": "ped ahead"})
    )


@pytest.fixture(params=["gemini", "openai"])
def teacher(request, gemini_standin, openai_standin):
    """(provider, stand-in server, settings factory) for each provider."""
    server = gemini_standin if request.param == "gemini" else openai_standin

    def settings(**kw):
        t = TeacherSettings(
            provider=request.param,
            base_url=server.base_url,
            model="teacher-test",
            api_key=KEY,
            timeout_s=kw.pop("timeout_s", 5.0),
            retries=kw.pop("retries", 1),
            backoff_s=0.01,
            deadline_s=kw.pop("deadline_s", 25.0),
            **kw.pop("teacher", {}),
        )
        return {"backend": "teacher", "teacher": t, **kw}

    return request.param, server, settings


def _sent_schema(provider: str, req) -> dict:
    if provider == "gemini":
        return req.body["generationConfig"]["responseSchema"]
    return req.body["response_format"]["json_schema"]["schema"]


def test_teacher_answers_with_a_schema_enum_of_s(serve, teacher, caplog):
    provider, server, settings = teacher
    server.push(_answer("yield", 0.8))
    caplog.set_level(logging.DEBUG)
    with serve(**settings()) as c:
        assert c.get("/readyz").json()["ready"] is True
        clip = [jpeg_b64(1, seed=i) for i in range(3)]
        r = c.post("/v1/strategy", json=body(1, clip_b64=clip, description="child on the kerb"))
        assert r.status_code == 200, r.text
        out = r.json()
        assert (out["strategy"], out["confidence"], out["backend"]) == ("yield", 0.8, "teacher")
        assert out["model"] == f"{provider}:teacher-test" and out["rationale"] == "ped ahead"
        backends = c.get("/v1/backends").text
    req = server.requests[-1]
    assert _sent_schema(provider, req)["properties"]["strategy"]["enum"] == S
    assert req.image_parts == 3 and any("child on the kerb" in t for t in req.texts)
    assert req.model == "teacher-test"
    # the key went to the server, and nowhere else
    if provider == "gemini":
        assert req.headers["x-goog-api-key"] == KEY
    else:
        assert req.headers["authorization"] == f"Bearer {KEY}"
    assert KEY not in r.text and KEY not in backends and KEY not in caplog.text


def test_request_overrides_from_settings_reach_the_server(serve, teacher):
    """A model that refuses a field (temperature 0, max_tokens) is reached by settings alone."""
    provider, server, settings = teacher
    server.push(_answer("stop"))
    extra = (
        {"extra_generation_config": {"maxOutputTokens": 512, "temperature": None}}
        if provider == "gemini"
        else {"extra_body": {"temperature": None}, "max_tokens_as": "max_completion_tokens"}
    )
    with serve(**settings(teacher=extra)) as c:
        r = c.post("/v1/strategy", json=body(0))
    assert r.status_code == 200 and r.json()["strategy"] == "stop", r.text
    sent = server.requests[-1].body
    if provider == "gemini":
        assert sent["generationConfig"]["maxOutputTokens"] == 512
        assert "temperature" not in sent["generationConfig"]
    else:
        assert "temperature" not in sent and "max_tokens" not in sent
        assert sent["max_completion_tokens"] == 256


def test_a_cut_answer_falls_back_and_says_it_was_cut(serve, teacher):
    provider, server, settings = teacher
    server.push(Reply.finished("MAX_TOKENS" if provider == "gemini" else "length", '{"strat'))
    with serve(**settings(fallback="keep", retries=0)) as c:
        r = c.post("/v1/strategy", json=body(0))
    assert r.status_code == 200 and r.json()["backend"] == "keep", r.text
    assert "token limit" in r.json()["fallback"]


def test_answer_outside_s_is_rejected_and_the_current_strategy_kept(serve, teacher):
    _, server, settings = teacher
    server.push(_answer("teleport"))
    with serve(**settings(fallback="keep")) as c:
        r = c.post("/v1/strategy", json=body(0))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["backend"] == "keep" and out["requested_backend"] == "teacher"
    assert out["strategy"] == "cruise" and out["confidence"] == 0.0  # nominal: none decided yet
    assert "teleport" in out["fallback"] and "not one of" in out["fallback"]


def test_failing_teacher_retries_then_falls_back_to_the_student(serve, teacher, student_ckpt):
    _, server, settings = teacher
    server.push(Reply.error(503), Reply.error(500))
    kw = {"fallback": "compact", "checkpoint_path": student_ckpt, "retries": 1}
    with serve(**settings(latency_profile="paper", **kw)) as c:
        r = c.post("/v1/strategy", json=body(3))
        metrics = c.get("/metrics").text
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["backend"] == "compact" and out["requested_backend"] == "teacher"
    assert out["model"].startswith("test-student@") and "HTTP 500" in out["fallback"]
    assert out["latency_ms"] == 11569.0 + 1701.0  # paper profile: both backends were asked
    assert len(server.requests) == 2  # one try + one bounded retry
    assert 'eamp_strategy_fallbacks_total{from_backend="teacher",to="compact"} 1.0' in metrics
    assert 'eamp_strategy_errors_total{backend="teacher",kind="answer"} 1.0' in metrics


def test_readyz_says_when_the_loaded_teacher_keeps_failing(serve, teacher):
    """Ready (the fallback answers), but degraded while the teacher's answers fail."""
    _, server, settings = teacher
    server.push(Reply.error(503), Reply.error(503), _answer("follow", 0.7))
    with serve(**settings(fallback="keep", retries=0)) as c:
        assert c.get("/readyz").json()["degraded"] is False
        for i in range(2):
            assert c.post("/v1/strategy", json=body(i)).json()["backend"] == "keep"
        r = c.get("/readyz")
        assert r.status_code == 200
        info = r.json()
        (t,) = [b for b in info["backends"] if b["name"] == "teacher"]
        assert info["degraded"] is True and t["failed_in_a_row"] == 2
        assert "last_failure" not in t and "503" not in r.text  # open endpoint: no detail
        (t,) = [b for b in c.get("/v1/backends").json()["loaded"] if b["name"] == "teacher"]
        assert t["failed_in_a_row"] == 2 and "HTTP 503" in t["last_failure"]
        assert c.post("/v1/strategy", json=body(2)).json()["backend"] == "teacher"
        info = c.get("/readyz").json()
        (t,) = [b for b in c.get("/v1/backends").json()["loaded"] if b["name"] == "teacher"]
    assert info["degraded"] is False and (t["failed_in_a_row"], t["last_failure"]) == (0, None)


def test_slow_teacher_times_out_into_the_fallback(serve, teacher):
    _, server, settings = teacher
    server.push(Reply.hang(5.0))
    with serve(**settings(fallback="keep", timeout_s=0.3, retries=0)) as c:
        r = c.post("/v1/strategy", json=body(0))
    assert r.status_code == 200, r.text
    assert "did not answer within 0.3 s" in r.json()["fallback"]


def test_a_teacher_that_never_answers_falls_back_within_the_call_deadline(serve, teacher):
    """Ten attempts of 0.3 s (and their pauses) do not fit a 1.5 s deadline: the fallback
    answers when the deadline is over, not after every attempt has run out. (httpx bounds
    each phase of an attempt, not the attempt: the deadline leaves room for the first one
    to end, however slowly it connects.)"""
    _, server, settings = teacher
    server.default = Reply.hang(5.0)  # every attempt
    retries = 9
    kw = {"fallback": "keep", "timeout_s": 0.3, "retries": retries, "deadline_s": 1.5}
    with serve(**settings(**kw)) as c:
        r = c.post("/v1/strategy", json=body(0))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["backend"] == "keep" and "within its deadline of 1.5 s" in out["fallback"]
    assert len(server.requests) < 1 + retries  # the attempts left were never made
    # and why the attempt before the deadline failed, which the retries would hide
    assert "the last failed attempt:" in out["fallback"] and "within 0.3 s" in out["fallback"]


def test_a_deadline_shorter_than_one_attempt_is_refused():
    with pytest.raises(ValueError, match=r"deadline_s .* is below timeout_s"):
        TeacherSettings(timeout_s=60.0, deadline_s=25.0)


@pytest.mark.parametrize(
    "url", ["http://[::1", "ftp://127.0.0.1/v1", "127.0.0.1:8000", "http:///v1"]
)
def test_a_teacher_url_that_cannot_be_reached_by_http_is_refused_at_start(url):
    with pytest.raises(ValueError, match="base_url"):
        TeacherSettings(provider="openai", base_url=url, model="m")


@pytest.mark.parametrize(
    ("url", "model"),
    [
        ("https://generativelanguage.googleapis.com/v1beta", "gemini-3.5-flash"),
        ("https://generativelanguage.googleapis.com/v1beta/models", "gemini-3.5-flash"),
        ("", "models/gemini-3.5-flash"),
    ],
)
def test_a_gemini_path_the_client_would_double_is_refused(url, model):
    with pytest.raises(ValueError, match=r"root|prefix"):
        TeacherSettings(provider="gemini", base_url=url, model=model)
    # an OpenAI-compatible server may name a model by its path (vLLM's --model)
    assert TeacherSettings(provider="openai", base_url="http://127.0.0.1:8001/v1", model=model)


@pytest.mark.parametrize("reply", [Reply.garbage(), Reply.malformed(), Reply.answer("stop!!")])
def test_garbage_answers_with_no_fallback_are_502(serve, teacher, reply):
    _, server, settings = teacher
    server.push(reply)
    server.default = reply
    with serve(**settings(fallback="none", retries=0)) as c:
        r = c.post("/v1/strategy", json=body(0))
    assert r.status_code == 502
    assert "teacher" in r.json()["detail"] and "fallback policy: none" in r.json()["detail"]


def test_unloadable_fallback_is_reported(serve, teacher, tmp_path):
    _, server, settings = teacher
    server.default = Reply.error(400)
    with serve(**settings(fallback="compact", checkpoint_path=tmp_path / "none.pt")) as c:
        assert c.get("/readyz").status_code == 200  # the selected backend is the teacher
        r = c.post("/v1/strategy", json=body(0))
    assert r.status_code == 502
    detail = r.json()["detail"]
    assert "HTTP 400" in detail and "fallback compact failed too" in detail
    assert "no student is loaded" in detail


@pytest.mark.parametrize("provider", ["gemini", "openai"])
def test_a_public_endpoint_without_a_key_is_not_ready_and_says_why(serve, provider):
    """Every call would be refused (401/403): say so at load, not as one 502 per request."""
    t = TeacherSettings(provider=provider, model="m")  # no base_url: the provider's own
    with serve(backend="teacher", teacher=t, fallback="none") as c:
        r = c.get("/readyz")
    assert r.status_code == 503
    assert "needs a key" in r.json()["reason"] and "EAMP_STRATEGY_TEACHER__API_KEY" in r.text
