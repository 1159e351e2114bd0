"""hf-lora end to end on the tiny offline Qwen3-VL + LoRA adapter, through the same code path
(shared.vlm.qwen.QwenVL.load + generate) that real Qwen3-VL-8B weights take."""

from __future__ import annotations

import base64
import io

import pytest

from services.strategy.images import decode_b64, decode_image
from services.strategy.parsing import AnswerError, parse_strategy_text
from tests.strategy.conftest import ego_json

SYSTEM = "You are the driving assistant of a delivery robot."


@pytest.fixture(scope="module")
def tiny_prompt(tmp_path_factory) -> object:
    """An edited strategy prompt file: the wording the tiny adapter was trained with."""
    from shared.vlm.tiny import tiny_samples

    sample = tiny_samples(2, seed=5)
    path = tmp_path_factory.mktemp("prompt") / "strategy.txt"
    path.write_text(sample[0].prompt)
    return path, sample


def _b64(img) -> str:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


@pytest.mark.parametrize("with_adapter", [True, False])
def test_hf_lora_serves_the_model_answer_or_says_why_not(
    serve, tiny_qwen_dir, tiny_qwen_lora_dir, tiny_prompt, with_adapter
):
    from shared.vlm.qwen import QwenVL, adapter_digest

    prompt_path, samples = tiny_prompt
    adapter = tiny_qwen_lora_dir if with_adapter else None
    reference = QwenVL.load(tiny_qwen_dir, adapter_path=adapter)
    suffix = f"+{adapter.name}@{adapter_digest(adapter)}" if adapter else ""
    with serve(
        backend="hf-lora",
        model_path=tiny_qwen_dir,
        adapter_path=adapter,
        prompt_path=prompt_path,
        hf_system=SYSTEM,
        fallback="keep",
        max_new_tokens=8,
    ) as c:
        ready = c.get("/readyz").json()
        assert ready["ready"] is True, ready
        assert ready["backends"][0]["model"] == f"{tiny_qwen_dir.name}{suffix}"
        outcomes = set()
        for sample in samples:
            b64 = _b64(sample.images[0])
            r = c.post("/v1/strategy", json={"image_b64": b64, "ego": ego_json()})
            assert r.status_code == 200, r.text
            out = r.json()
            img = decode_image(decode_b64(b64, "x"), "x").image
            raw = reference.generate([img], sample.prompt, system=SYSTEM, max_new_tokens=8)
            try:
                expected = parse_strategy_text(raw).strategy.value
            except AnswerError:  # the service must refuse it too and say so
                assert out["backend"] == "keep" and "hf-lora answer rejected" in out["fallback"]
                outcomes.add("rejected")
            else:
                assert (out["strategy"], out["backend"], out["fallback"]) == (
                    expected,
                    "hf-lora",
                    None,
                )
                outcomes.add("answered")
        assert outcomes  # every sample checked against the reference model


def test_hf_lora_without_model_path_is_not_ready(serve):
    with serve(backend="hf-lora") as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and "EAMP_STRATEGY_MODEL_PATH" in r.json()["reason"]
        assert c.post("/v1/strategy", json={"image_b64": "x", "ego": ego_json()}).status_code in (
            400,
            503,
        )


def test_hf_lora_with_a_bad_prompt_file_is_not_ready(serve, tiny_qwen_dir, tmp_path):
    bad = tmp_path / "p.txt"
    bad.write_text("speed {speed_kmh}")
    with serve(backend="hf-lora", model_path=tiny_qwen_dir, prompt_path=bad) as c:
        reason = c.get("/readyz").json()["reason"]
        assert "unknown placeholder(s) ['speed_kmh']" in reason


def test_hf_lora_sends_the_configured_system_prompt(tiny_qwen_dir, tiny_prompt):
    """EAMP_STRATEGY_HF_SYSTEM reaches the model: the backend's answer is the reference
    model's with that system prompt, which differs from its answer without one."""
    from services.strategy.backends.base import BackendContext, StrategyInput
    from services.strategy.backends.hf_lora import HFLoraBackend, vlm_request
    from services.strategy.config import StrategySettings
    from services.strategy.prompt import StrategyPrompt
    from shared.messages import EgoState
    from shared.vlm.qwen import QwenVL

    prompt_path, samples = tiny_prompt
    img = decode_image(decode_b64(_b64(samples[0].images[0]), "x"), "x")
    inp = StrategyInput(image=img, ego=EgoState(**ego_json()))
    images, text, _ = vlm_request(StrategyPrompt.load(prompt_path), inp)
    reference = QwenVL.load(tiny_qwen_dir)
    with_system = reference.generate(images, text, system=SYSTEM, max_new_tokens=12)
    assert with_system != reference.generate(images, text, max_new_tokens=12)  # it tells
    settings = StrategySettings(
        backend="hf-lora",
        model_path=tiny_qwen_dir,
        prompt_path=prompt_path,
        hf_system=SYSTEM,
        bus=False,
        max_new_tokens=12,
    )
    backend = HFLoraBackend(BackendContext(settings=settings))
    backend.load_sync()
    assert backend.answer_text(inp) == with_system
