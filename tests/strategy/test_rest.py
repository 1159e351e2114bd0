"""Every endpoint and error path of the REST API, on real uvicorn with a real tiny student."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import random

import pytest
from PIL import Image

from services.strategy import student as st
from services.strategy.images import decode_b64, decode_image
from services.strategy.synthetic import synthetic_image
from shared.messages import STRATEGIES, EgoState
from tests.strategy.conftest import body, ego_json, jpeg_b64


def _car(**kw) -> dict:
    car = {
        "id": 1,
        "cls": "car",
        "x_m": 12.0,
        "y_m": 0.0,
        "yaw_rad": 0.0,
        "vx_mps": 2.0,
        "vy_mps": 0.0,
        "length_m": 4.3,
        "width_m": 1.85,
        "confidence": 0.9,
    }
    return {**car, **kw}


def _png_b64(size=(128, 96), mode="RGB", fmt="PNG") -> str:
    buf = io.BytesIO()
    Image.new(mode, size, 128).save(buf, format=fmt)
    return base64.b64encode(buf.getvalue()).decode()


def test_endpoints_with_a_loaded_student(serve, student_ckpt):
    with serve(checkpoint_path=student_ckpt) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        ready = c.get("/readyz")
        assert ready.status_code == 200 and ready.json()["ready"] is True
        rows = c.get("/v1/strategies").json()["strategies"]
        assert [s["name"] for s in rows] == [s.value for s in STRATEGIES]
        assert all(r["meaning"] for r in rows)
        assert c.get("/docs").status_code == 200
        assert "/v1/strategy" in c.get("/openapi.json").json()["paths"]
        assert c.get("/v1/backends").json()["known"] == ["compact", "hf-lora", "teacher"]

        req = body(2)
        r = c.post("/v1/strategy", json=req)
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["backend"] == out["requested_backend"] == "compact"
        sha = hashlib.sha256(student_ckpt.read_bytes()).hexdigest()[:16]
        assert out["model"] == f"test-student@{sha}"  # the card's name and the file's digest
        assert out["fallback"] is None
        assert out["latency_ms"] == out["compute_ms"] > 0  # measured profile
        # the service's answer is the argmax of the very same checkpoint run directly
        loaded = st.load_checkpoint(student_ckpt)
        (compact,) = [b for b in ready.json()["backends"] if b["name"] == "compact"]
        assert compact["weights_sha256_16"] == loaded.weights_digest
        img = decode_image(decode_b64(req["image_b64"], "x"), "x").image
        x, e = st.preprocess(img, EgoState(**req["ego"]), loaded.config)
        probs = st.distribution(loaded.model.predict_proba(x[None], e[None])[0])
        best = max(probs, key=probs.get)
        assert out["strategy"] == best.value
        assert out["confidence"] == pytest.approx(probs[best], abs=1e-5)
        assert sum(out["probabilities"].values()) == pytest.approx(1.0, abs=1e-4)

        png = c.post("/v1/strategy", json=body(0, image_b64=_png_b64(), clip_b64=[_png_b64()] * 3))
        assert png.status_code == 200, png.text

        metrics = c.get("/metrics")
        assert metrics.status_code == 200
        text = metrics.text
        assert (
            'eamp_strategy_requests_total{backend="compact",outcome="ok",source="rest"} 2.0' in text
        )
        assert 'eamp_strategy_backend_latency_seconds_count{backend="compact"} 2.0' in text
        assert "eamp_strategy_fallbacks_total" in text or "eamp_strategy_fallbacks" in text
        assert "eamp_strategy_errors" in text


@pytest.mark.parametrize(
    ("change", "status", "message"),
    [
        ({"image_b64": "not base64!!"}, 400, "image_b64: not valid base64"),
        ({"image_b64": base64.b64encode(b"hello world").decode()}, 400, "not a JPEG or PNG"),
        ({"image_b64": _png_b64((8, 8))}, 400, "wrong size 8x8"),
        ({"image_b64": _png_b64((5000, 20), mode="L")}, 400, "wrong size 5000x20"),
        ({"image_b64": _png_b64((4096, 16), mode="L")}, 400, "4096x16 is a strip (256:1)"),
        ({"image_b64": _png_b64(fmt="GIF")}, 400, "format GIF is not accepted"),
        ({"clip_b64": [jpeg_b64(size=(64, 48))]}, 400, "clip_b64[0]: wrong size 64x48"),
        ({"clip_b64": [jpeg_b64()] * 4}, 422, "clip_b64"),
        ({"backend": "oracle"}, 400, "unknown backend 'oracle'; known: compact, hf-lora, teacher"),
        ({"backend": "teacher"}, 503, "not loaded in this service"),
        ({"ego": ego_json(speed_mps=float("nan"))}, 422, "ego.speed_mps: Input should be a finite"),
        ({"ego": {"tick": 1}}, 422, "ego.sim_time_s: missing field"),
        ({"ego": ego_json(speed_mps="4.2")}, 422, "ego.speed_mps: Input should be a valid number"),
        ({"ego": ego_json(tick=True)}, 422, "ego.tick: Input should be a valid integer"),
        (
            {"objects": {"sim_time_s": 0.0, "tick": 1, "objects": [_car(x_m=float("inf"))]}},
            422,
            "objects.objects.0.x_m: Input should be a finite number",
        ),
        ({"surprise": 1}, 422, "surprise"),
    ],
)
def test_bad_input_gets_a_4xx_that_says_what_is_wrong(student_client, change, status, message):
    req = body(1)
    req.update(change)
    r = student_client.post(
        "/v1/strategy", content=json.dumps(req), headers={"content-type": "application/json"}
    )
    assert r.status_code == status, r.text
    assert message in r.json()["detail"]


def test_missing_fields_and_non_json(student_client):
    c = student_client
    r = c.post("/v1/strategy", json={"ego": ego_json()})
    assert r.status_code == 422 and "image_b64: missing field" in r.json()["detail"]
    r = c.post("/v1/strategy", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.json()["detail"]


def test_a_body_that_is_not_json_says_so_and_is_counted(student_client):
    c = student_client
    r = c.post("/v1/strategy", content=b"ego=1", headers={"content-type": "text/plain"})
    assert r.status_code == 422 and "Content-Type: application/json" in r.json()["detail"]
    assert "text/plain" in r.json()["detail"]
    r = c.post(
        "/v1/strategy", content=b'{"ego": "\xff\xfe"}', headers={"content-type": "application/json"}
    )
    assert r.status_code == 400, r.text
    assert r.json()["detail"].startswith("the body is not a JSON document that can be parsed")
    r = c.post("/v1/strategy", json=body(1, image_b64=base64.b64encode(b"hello").decode()))
    assert r.status_code == 400 and "BytesIO" not in r.json()["detail"]

    def rejected(reason: str) -> float:
        line = f'eamp_strategy_rejected_total{{reason="{reason}",source="rest"}} '
        text = c.get("/metrics").text
        return float(text.split(line)[1].split()[0]) if line in text else 0.0

    before = rejected("image"), rejected("request")
    c.post("/v1/strategy", json=body(1, image_b64=base64.b64encode(b"hello").decode()))
    c.post("/v1/strategy", content=b"ego=1", headers={"content-type": "text/plain"})
    assert (rejected("image"), rejected("request")) == (before[0] + 1, before[1] + 1)


def test_oversized_bodies_get_413(serve, student_ckpt):
    with serve(checkpoint_path=student_ckpt, max_body_bytes=64 * 1024) as c:
        big = body(0, image_b64="A" * 70_000)
        r = c.post("/v1/strategy", json=big)
        assert r.status_code == 413 and "limit is 65536 bytes" in r.json()["detail"]

        def chunks():  # no Content-Length: the limit applies while streaming
            for _ in range(40):
                yield b" " * 4096

        r = c.post("/v1/strategy", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413
        assert c.post("/v1/strategy", json=body(0)).status_code == 200


def test_no_student_means_not_ready_and_503(serve, tmp_path):
    with serve(checkpoint_path=tmp_path / "none.pt") as c:
        assert c.get("/healthz").status_code == 200
        ready = c.get("/readyz")
        assert ready.status_code == 503 and ready.json()["ready"] is False
        assert "no student is loaded" in ready.json()["reason"]
        r = c.post("/v1/strategy", json=body(0))
        assert r.status_code == 503
        assert "no student is loaded" in r.json()["detail"] and "strategy" not in r.json()
        assert 'outcome="unavailable"' in c.get("/metrics").text


def test_strategies_show_the_controller_templates(serve, student_ckpt, tmp_path):
    toml = tmp_path / "t.toml"
    toml.write_text('[strategies.stop]\ndescription = "halt"\ntheta = { d_min_m = 1.0 }\n')
    with serve(checkpoint_path=student_ckpt, templates_path=toml) as c:
        rows = {r["name"]: r for r in c.get("/v1/strategies").json()["strategies"]}
    assert rows["stop"]["template"] == {"description": "halt", "theta": {"d_min_m": 1.0}}
    assert rows["cruise"]["template"] is None and rows["cruise"]["meaning"]


def test_strategies_follow_the_controllers_templates_by_default(tmp_path, monkeypatch):
    from services.strategy.config import DEFAULT_TEMPLATES, StrategySettings

    monkeypatch.delenv("EAMP_CONTROLLER_TEMPLATES", raising=False)
    assert StrategySettings(bus=False).templates_path == DEFAULT_TEMPLATES
    monkeypatch.setenv("EAMP_CONTROLLER_TEMPLATES", str(tmp_path / "tuned.toml"))
    assert StrategySettings(bus=False).templates_path == tmp_path / "tuned.toml"  # what it drives


def test_bearer_auth_on(serve, student_ckpt):
    with serve(checkpoint_path=student_ckpt, api_token="s3cret-token") as c:
        r = c.post("/v1/strategy", json=body(0))
        assert r.status_code == 401 and "missing bearer token" in r.json()["detail"]
        assert r.headers["www-authenticate"] == "Bearer"
        bad = {"Authorization": "Bearer nope"}
        assert c.post("/v1/strategy", json=body(0), headers=bad).status_code == 401
        assert c.get("/metrics").status_code == 401
        good = {"Authorization": "Bearer s3cret-token"}
        assert c.post("/v1/strategy", json=body(0), headers=good).status_code == 200
        assert c.get("/v1/strategies", headers=good).status_code == 200
        assert c.get("/metrics", headers=good).status_code == 200
        # probes stay open for orchestrators; the token never appears in any answer
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        assert "s3cret-token" not in c.get("/openapi.json").text
        assert "s3cret-token" not in c.get("/v1/backends", headers=good).text


def test_auth_off_needs_no_header(student_client):
    assert student_client.post("/v1/strategy", json=body(0)).status_code == 200
    assert student_client.get("/metrics").status_code == 200


def test_env_token_and_prefix(monkeypatch, student_ckpt):
    from services.strategy.config import StrategySettings

    monkeypatch.setenv("EAMP_API_TOKEN", "tok-xyz-123")
    monkeypatch.setenv("EAMP_STRATEGY_BACKEND", "Teacher")
    monkeypatch.setenv("EAMP_STRATEGY_TEACHER__PROVIDER", "openai")
    monkeypatch.setenv("EAMP_STRATEGY_PRELOAD", "compact, hf-lora")
    s = StrategySettings()
    assert s.backends_to_load() == ["teacher", "compact", "hf-lora"]
    assert s.api_token.get_secret_value() == "tok-xyz-123" and s.backend == "teacher"
    assert s.teacher.provider == "openai" and "tok-xyz-123" not in repr(s)


def test_unknown_backend_in_settings_fails_fast():
    from services.strategy.config import StrategySettings
    from services.strategy.main import create_app

    with pytest.raises(KeyError, match="known: compact, hf-lora, teacher"):
        create_app(StrategySettings(backend="magic", bus=False))


def test_synthetic_samples_are_balanced_and_seeded():
    from services.strategy.synthetic import synthetic_samples

    a, b = synthetic_samples(12, seed=3), synthetic_samples(12, seed=3)
    assert [s.strategy for s in a] == list(STRATEGIES) * 2
    assert all(x.image.tobytes() == y.image.tobytes() for x, y in zip(a, b, strict=True))
    assert synthetic_image(0, random.Random(0)).size == (128, 96)
