"""The OpenAI-compatible and Gemini clients against real local HTTP servers speaking those APIs."""

from __future__ import annotations

import base64
import email.utils
import json
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import pytest

from shared.vlm import (
    GeminiClient,
    OpenAIChatClient,
    VLMBadResponse,
    VLMConnectionError,
    VLMHTTPError,
    VLMTimeout,
    VLMTruncated,
)
from shared.vlm.openai_chat import missing_v1_hint
from tests.support.standins import Reply, StandinServer

KEY = "sk-test-SECRET-7f3a9c"
JPEGS = [b"\xff\xd8\xff\xe0fake-jpeg-%d" % i for i in range(3)]
SCHEMA = {
    "title": "strategy_answer",
    "type": "object",
    "properties": {"strategy": {"type": "string", "enum": ["cruise", "yield", "stop"]}},
    "required": ["strategy"],
}


@dataclass
class Provider:
    """One remote API: its stand-in and a call through the real client."""

    name: str
    server: StandinServer
    call: Callable[..., Awaitable[str]]
    client: Any


def _make(name: str, server: StandinServer, http: httpx.AsyncClient, **kw: Any) -> Provider:
    # 2 s: a loaded machine can take longer than 0.5 s to answer, and a timed-out
    # request is retried and takes the next canned reply, which fails the test
    opts = {"timeout_s": 2.0, "retries": 2, "backoff_s": 0.01} | kw
    if name == "openai":
        client = OpenAIChatClient(server.base_url, "standin-vl", KEY, http, **opts)

        async def call(prompt: str, images=(), system=None, schema=None) -> str:
            return await client.complete(prompt, images, system=system, json_schema=schema)

    else:
        client = GeminiClient(
            server.base_url, model="gemini-standin", api_key=KEY, http=http, **opts
        )

        async def call(prompt: str, images=(), system=None, schema=None) -> str:
            return await client.generate(prompt, images, system=system, response_schema=schema)

    return Provider(name, server, call, client)


@pytest.fixture(params=["openai", "gemini"])
async def provider(request, openai_standin, gemini_standin):
    server = openai_standin if request.param == "openai" else gemini_standin
    async with httpx.AsyncClient() as http:
        yield _make(request.param, server, http)


async def test_success_sends_images_schema_and_key_header(provider: Provider) -> None:
    provider.server.push(Reply.answer('{"strategy": "yield"}'))
    text = await provider.call("Pick a strategy.", JPEGS, system="You drive.", schema=SCHEMA)
    assert json.loads(text) == {"strategy": "yield"}
    [req] = provider.server.requests
    assert req.image_parts == 3
    assert "Pick a strategy." in req.texts
    body = req.body
    if provider.name == "openai":
        assert req.path == "/v1/chat/completions"
        assert req.headers["authorization"] == f"Bearer {KEY}"
        assert body["model"] == "standin-vl"
        assert body["messages"][0] == {"role": "system", "content": "You drive."}
        parts = body["messages"][1]["content"]
        urls = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
        assert urls[0].startswith("data:image/jpeg;base64,")
        assert base64.b64decode(urls[0].split(",", 1)[1]) == JPEGS[0]
        assert body["response_format"]["type"] == "json_schema"
        assert body["response_format"]["json_schema"]["schema"] == SCHEMA
    else:
        assert req.path == "/v1beta/models/gemini-standin:generateContent"
        assert req.headers["x-goog-api-key"] == KEY
        assert "authorization" not in req.headers
        parts = body["contents"][0]["parts"]
        inline = [p["inline_data"] for p in parts if "inline_data" in p]
        assert inline[2]["mime_type"] == "image/jpeg"
        assert base64.b64decode(inline[2]["data"]) == JPEGS[2]
        assert body["system_instruction"] == {"parts": [{"text": "You drive."}]}
        assert body["generationConfig"]["responseMimeType"] == "application/json"
        assert body["generationConfig"]["responseSchema"] == SCHEMA


async def test_no_schema_means_no_structured_output_request(provider: Provider) -> None:
    assert await provider.call("Hello") == "ok"
    body = provider.server.requests[0].body
    if provider.name == "openai":
        assert "response_format" not in body
    else:
        assert "responseSchema" not in body["generationConfig"]
        assert "system_instruction" not in body


@pytest.mark.parametrize("status", [500, 502, 503, 429])
async def test_retries_retryable_status_then_succeeds(provider: Provider, status: int) -> None:
    provider.server.push(Reply.error(status), Reply.error(status), Reply.answer("stop"))
    assert await provider.call("go") == "stop"
    assert len(provider.server.requests) == 3


async def test_gives_up_after_bounded_retries(provider: Provider) -> None:
    provider.server.default = Reply.error(503)
    with pytest.raises(VLMHTTPError) as info:
        await provider.call("go")
    assert info.value.status == 503
    assert len(provider.server.requests) == 3  # 1 + retries


@pytest.mark.parametrize("status", [400, 401, 403, 404, 422])
async def test_other_4xx_fail_at_once(provider: Provider, status: int) -> None:
    provider.server.default = Reply.error(status)
    with pytest.raises(VLMHTTPError) as info:
        await provider.call("go")
    assert info.value.status == status
    assert len(provider.server.requests) == 1


async def test_wrong_key_is_401_without_retry(provider: Provider) -> None:
    provider.server.require_key = "another-key"
    with pytest.raises(VLMHTTPError) as info:
        await provider.call("go")
    assert info.value.status == 401
    assert len(provider.server.requests) == 1


async def test_timeout_raises_after_bounded_retries(openai_standin, gemini_standin) -> None:
    for name, server in (("openai", openai_standin), ("gemini", gemini_standin)):
        server.default = Reply.hang()
        async with httpx.AsyncClient() as http:
            p = _make(name, server, http, timeout_s=0.2, retries=1)
            with pytest.raises(VLMTimeout, match="did not answer within"):
                await p.call("go")
        assert len(server.requests) == 2


async def test_slow_answer_within_timeout_is_fine(provider: Provider) -> None:
    provider.server.push(Reply.answer("cruise", delay_s=0.05))
    assert await provider.call("go") == "cruise"


async def test_timeout_then_success_recovers(provider: Provider) -> None:
    provider.server.push(Reply.hang(), Reply.answer("follow"))
    assert await provider.call("go") == "follow"
    assert len(provider.server.requests) == 2


@pytest.mark.parametrize("reply", [Reply.garbage(), Reply.malformed(), Reply.empty()])
async def test_garbage_raises_bad_response_without_retry(provider: Provider, reply: Reply) -> None:
    provider.server.push(reply)
    with pytest.raises(VLMBadResponse):
        await provider.call("go")
    assert len(provider.server.requests) == 1


async def test_unreachable_server_raises_connection_error() -> None:
    from tests.conftest import free_port

    url = f"http://127.0.0.1:{free_port()}"
    async with httpx.AsyncClient() as http:
        client = OpenAIChatClient(
            url + "/v1", "m", KEY, http, timeout_s=0.5, retries=1, backoff_s=0.01
        )
        with pytest.raises(VLMConnectionError) as info:
            await client.complete("go")
    assert KEY not in str(info.value)


async def test_key_never_in_logs_exceptions_or_repr(
    provider: Provider, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    # a server that echoes the key back in its error body, as some do
    echo = f'{{"error": "invalid key {KEY}"}}'
    provider.server.push(Reply.error(500, body=echo), Reply.error(401, body=echo))
    with pytest.raises(VLMHTTPError) as info:
        await provider.call("go")
    assert len(provider.server.requests) == 2
    seen = [
        r.headers.get("authorization", "") + r.headers.get("x-goog-api-key", "")
        for r in provider.server.requests
    ]
    assert all(KEY in s for s in seen)  # it was sent as a header ...
    assert caplog.records  # ... the retry was logged ...
    for record in caplog.records:  # ... but the key appears nowhere else
        assert KEY not in record.getMessage()
        assert KEY not in str(record.args)
    assert KEY not in str(info.value) and KEY not in repr(info.value)
    assert "***" in str(info.value)
    assert KEY not in repr(provider.client)
    assert KEY not in str(vars(provider.client).get("api_key", ""))


def test_retry_after_is_read_from_headers_and_gemini_retry_info() -> None:
    from shared.vlm._http import _retry_after_s

    def resp(headers: dict[str, str] | None = None, body: Any = None) -> httpx.Response:
        return httpx.Response(429, headers=headers or {}, json=body)

    assert _retry_after_s(resp({"Retry-After": "2"})) == 2.0
    assert _retry_after_s(resp({"Retry-After": "3600"})) == 3600.0  # post_json decides
    assert _retry_after_s(resp({"Retry-After": "Wed, 21 Oct 2015 07:28:00 GMT"})) == 0.0
    soon = email.utils.format_datetime(datetime.now(UTC) + timedelta(seconds=30), usegmt=True)
    assert 25.0 < _retry_after_s(resp({"Retry-After": soon})) <= 30.0
    assert _retry_after_s(resp({"retry-after-ms": "1500"})) == 1.5
    info = {"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": "58s"}
    assert _retry_after_s(resp(body={"error": {"code": 429, "details": [info]}})) == 58.0
    assert _retry_after_s(resp()) == 0.0


async def test_a_wait_beyond_the_cap_and_a_spent_quota_are_not_retried(
    openai_standin, gemini_standin
) -> None:
    """A quota that resets in a minute, or an account without credit: retrying in a second
    spends the attempts (and the deadline) on the same answer."""
    async with httpx.AsyncClient() as http:
        gm = _make("gemini", gemini_standin, http)
        gemini_standin.push(Reply.error(429, retry_delay="58s"))
        with pytest.raises(VLMHTTPError, match="asks to wait 58 s"):
            await gm.call("go")
        oa = _make("openai", openai_standin, http)
        openai_standin.push(Reply.error(429, code="insufficient_quota"))
        with pytest.raises(VLMHTTPError, match="not retried"):
            await oa.call("go")
        openai_standin.push(Reply.error(429, headers={"retry-after-ms": "20"}), Reply.answer("go"))
        assert await oa.call("go") == "go"  # a short wait is waited out, then retried
    assert len(gemini_standin.requests) == 1 and len(openai_standin.requests) == 3


@pytest.mark.parametrize(
    ("name", "reply", "error", "match"),
    [
        ("openai", Reply.finished("length", '{"strategy": "yi'), VLMTruncated, "token limit"),
        ("openai", Reply.finished("length"), VLMTruncated, "after 0 characters"),
        ("openai", Reply.finished("content_filter"), VLMBadResponse, "content_filter"),
        ("openai", Reply.refusal("I can't help"), VLMBadResponse, "refused.*I can't help"),
        ("gemini", Reply.finished("MAX_TOKENS", '{"strategy": "yi'), VLMTruncated, "MAX_TOKENS"),
        ("gemini", Reply.finished("MAX_TOKENS"), VLMTruncated, "before any text"),
        ("gemini", Reply.finished("SAFETY"), VLMBadResponse, "finish SAFETY"),
        ("gemini", Reply.finished("RECITATION", "partial"), VLMBadResponse, "RECITATION"),
    ],
)
async def test_an_answer_that_did_not_finish_says_why(
    openai_standin, gemini_standin, name, reply, error, match
) -> None:
    server = openai_standin if name == "openai" else gemini_standin
    server.push(reply)
    async with httpx.AsyncClient() as http:
        with pytest.raises(error, match=match) as info:
            await _make(name, server, http).call("go")
    if error is VLMTruncated:
        assert info.value.text == reply.text  # what came, for a caller that can use it
    assert len(server.requests) == 1  # not retried: it would end the same way


def test_gemini_thought_parts_are_not_the_answer() -> None:
    body = {
        "candidates": [
            {
                "content": {
                    "role": "model",
                    "parts": [{"text": "Let me think...", "thought": True}, {"text": "yield"}],
                },
                "finishReason": "STOP",
            }
        ]
    }
    from shared.vlm.gemini import _first_candidate_text

    assert _first_candidate_text(body, "u") == "yield"


async def test_openai_token_limit_field_follows_the_server(openai_standin) -> None:
    from shared.vlm.openai_chat import max_tokens_field

    assert max_tokens_field("https://api.openai.com/v1") == "max_completion_tokens"
    assert max_tokens_field("http://127.0.0.1:8001/v1") == "max_tokens"
    assert max_tokens_field("http://127.0.0.1:8001/v1", "max_completion_tokens") == (
        "max_completion_tokens"
    )
    async with httpx.AsyncClient() as http:
        client = OpenAIChatClient(
            openai_standin.base_url, "m", None, http, max_tokens_as="max_completion_tokens"
        )
        await client.complete("hi", max_tokens=40)
    body = openai_standin.requests[0].body
    assert body["max_completion_tokens"] == 40 and "max_tokens" not in body


async def test_gemini_3_keeps_its_default_temperature(gemini_standin) -> None:
    async with httpx.AsyncClient() as http:
        for model in ("gemini-3.5-flash", "gemini-2.5-flash"):
            await GeminiClient(
                gemini_standin.base_url, model=model, api_key=None, http=http
            ).generate("hi")
    new, old = (r.body["generationConfig"] for r in gemini_standin.requests)
    assert "temperature" not in new and old["temperature"] == 0


async def test_extra_body_and_schema_name(openai_standin, gemini_standin) -> None:
    async with httpx.AsyncClient() as http:
        oa = OpenAIChatClient(
            openai_standin.base_url, "m", None, http,
            extra_body={"max_completion_tokens": 64, "max_tokens": None, "seed": 7},
        )  # fmt: skip
        await oa.complete("hi", json_schema={"title": "my answer!", "type": "object"})
        gm = GeminiClient(
            gemini_standin.base_url, model="g", api_key=None, http=http,
            extra_generation_config={"maxOutputTokens": 64},
        )  # fmt: skip
        await gm.generate("hi")
    body = openai_standin.requests[0].body
    assert body["max_completion_tokens"] == 64 and "max_tokens" not in body and body["seed"] == 7
    assert body["response_format"]["json_schema"]["name"] == "my_answer_"
    assert body["response_format"]["json_schema"]["strict"] is False
    assert "authorization" not in openai_standin.requests[0].headers  # no key, no header
    assert gemini_standin.requests[0].body["generationConfig"]["maxOutputTokens"] == 64
    assert "x-goog-api-key" not in gemini_standin.requests[0].headers


async def test_png_bytes_are_labelled_png(provider: Provider) -> None:
    png = b"\x89PNG\r\n\x1a\n" + b"\x00" * 8
    await provider.call("what is this?", [png, JPEGS[0]])
    [req] = provider.server.requests
    assert req.images == [("image/png", png), ("image/jpeg", JPEGS[0])]


async def test_standin_responder_answers_from_the_request(provider: Provider) -> None:
    provider.server.responder = lambda req: Reply.answer(
        f"{req.image_parts} images: {req.texts[-1]}"
    )
    assert await provider.call("count them", JPEGS[:2]) == "2 images: count them"
    provider.server.push(Reply.answer("scripted first"))
    assert await provider.call("again") == "scripted first"  # the script wins over the responder
    assert await provider.call("x", JPEGS) == "3 images: x"


async def test_a_404_from_a_base_url_without_v1_says_so(openai_standin) -> None:
    root = openai_standin.base_url.removesuffix("/v1")  # the stand-in serves /v1/... only
    async with httpx.AsyncClient() as http:
        client = OpenAIChatClient(root + "/", "standin-vl", KEY, http, timeout_s=2.0)
        with pytest.raises(VLMHTTPError, match=rf"has no /v1: .* answer at {root}/v1$") as info:
            await client.complete("go")
        assert info.value.status == 404
        openai_standin.default = Reply.error(404)  # a 404 of its own with /v1: no hint
        client = OpenAIChatClient(openai_standin.base_url, "standin-vl", KEY, http)
        with pytest.raises(VLMHTTPError) as info:
            await client.complete("go")
        assert "/v1" not in str(info.value).split("answered HTTP 404")[1]
    for versioned in ("http://h/v1beta/openai", "http://h/api/v2", "http://h/v1/"):
        assert missing_v1_hint(versioned) is None  # Gemini's OpenAI layout among them
    assert missing_v1_hint("http://h:8001/") is not None


async def test_a_key_cut_by_the_excerpt_or_echoed_in_an_answer_is_masked(
    provider: Provider,
) -> None:
    # redaction before the 200-character cut: a key across it would show its first part
    provider.server.push(Reply.error(400, body="x" * 193 + KEY))
    with pytest.raises(VLMHTTPError) as info:
        await provider.call("go")
    assert KEY[:7] not in str(info.value)
    # a 2xx answer that echoes the key reaches the caller (and its logs) masked
    provider.server.push(Reply.answer(f"not json, key {KEY}"))
    got = await provider.call("go")
    assert got == "not json, key ***"


async def test_an_openai_refusal_that_echoes_the_key_is_masked(openai_standin) -> None:
    openai_standin.push(Reply.refusal(f"I won't use {KEY}"))
    async with httpx.AsyncClient() as http:
        with pytest.raises(VLMBadResponse) as info:
            await _make("openai", openai_standin, http).call("go")
    assert KEY not in str(info.value) and "***" in str(info.value)


def test_redact_also_masks_a_key_as_a_repr_escapes_it() -> None:
    from shared.vlm._http import redact

    header = b"Bearer sk-1\n"
    text = f"Illegal header value {header!r}"  # as h11 says it: the newline escaped
    assert text.endswith("sk-1\\n'") and "sk-1" not in redact(text, "sk-1\n")
