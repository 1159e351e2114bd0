"""The hf-vlm gate end to end on the tiny random Qwen3-VL (the real loading/generation path).

The random model answers garbage, so the test asserts what the strict parser does with
whatever it says, through the backend, and that the 3 frames reached the model.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from services.trigger.backends import build_backend
from services.trigger.backends.hf_vlm import HFVLMGate
from services.trigger.parse import parse_gate_answer
from services.trigger.policies import PCSETPolicy
from services.trigger.settings import TriggerSettings
from tests.trigger.helpers import clip_at


@pytest.fixture(scope="module")
def hf_gate(tiny_qwen_dir: Path, tmp_path_factory) -> HFVLMGate:
    prompt = tmp_path_factory.mktemp("prompt") / "gate.txt"
    prompt.write_text("Is anyone behaving anomalously? Answer 0 or 1: <description>.\n")
    s = TriggerSettings(
        backend="hf-vlm", hf_model_path=tiny_qwen_dir, prompt_file=prompt, max_new_tokens=8
    )
    g = build_backend("hf-vlm", s)
    assert isinstance(g, HFVLMGate)
    return g


async def test_answer_goes_through_the_strict_parser(hf_gate: HFVLMGate) -> None:
    r = await hf_gate.evaluate(clip_at(12))
    answer = hf_gate.last_answer
    assert isinstance(answer, str)
    parsed = parse_gate_answer(answer)
    if parsed is None:  # what a random model almost always says
        assert (r.bit, r.ok, r.error) == (False, False, "unparseable")
        assert hf_gate.stats["unparseable"] >= 1
    else:
        assert (r.bit, r.description, r.ok) == (parsed.bit, parsed.description, True)
    assert hf_gate.stats["answers"] >= 1


async def test_pcset_over_hf_vlm_is_deterministic(hf_gate: HFVLMGate) -> None:
    pol = PCSETPolicy(hf_gate, k=2, m=2)
    a = [await pol.evaluate(clip_at(t)) for t in (5, 9)]
    answers_a = hf_gate.last_answer
    pol.reset()
    b = [await pol.evaluate(clip_at(t)) for t in (5, 9)]
    assert a == b and hf_gate.last_answer == answers_a  # greedy decoding, same clip


def test_three_images_reach_the_model(hf_gate: HFVLMGate) -> None:
    from shared.vlm.qwen import build_inputs

    clip = clip_at(12)
    images = [f.to_pil() for f in clip.frames]
    inputs = build_inputs(hf_gate.vlm.tokenizer, hf_gate.vlm.image_processor, images, "x")
    assert inputs["image_grid_thw"].shape[0] == 3


def test_missing_model_path_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="EAMP_TRIGGER_HF_MODEL_PATH"):
        build_backend("hf-vlm", TriggerSettings(backend="hf-vlm"))
