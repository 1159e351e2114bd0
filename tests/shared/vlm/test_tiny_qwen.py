"""The tiny Qwen3-VL builds offline, deterministically, and runs through QwenVL like real ones."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shared.vlm import VLMError
from shared.vlm.qwen import QwenVL
from shared.vlm.tiny import SPECIAL_TOKENS, build_tiny_qwen3_vl
from tests.shared.vlm.conftest import frames

CHECKPOINT_FILES = {
    "config.json",
    "generation_config.json",
    "model.safetensors",
    "tokenizer.json",
    "tokenizer_config.json",
    "preprocessor_config.json",
}


@pytest.fixture(scope="module")
def tiny(tiny_qwen_dir: Path) -> QwenVL:
    return QwenVL.load(tiny_qwen_dir)


def test_checkpoint_layout_and_token_ids(tiny_qwen_dir: Path, tiny: QwenVL) -> None:
    assert {p.name for p in tiny_qwen_dir.iterdir()} >= CHECKPOINT_FILES
    config = json.loads((tiny_qwen_dir / "config.json").read_text())
    assert config["model_type"] == "qwen3_vl"
    tok = tiny.tokenizer
    ids = {t: tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    assert len(set(ids.values())) == len(SPECIAL_TOKENS)
    assert config["image_token_id"] == ids["<|image_pad|>"]
    assert config["video_token_id"] == ids["<|video_pad|>"]
    assert config["vision_start_token_id"] == ids["<|vision_start|>"]
    assert config["vision_end_token_id"] == ids["<|vision_end|>"]
    assert config["text_config"]["vocab_size"] >= len(tok)
    assert config["vision_config"]["out_hidden_size"] == config["text_config"]["hidden_size"]
    pre = json.loads((tiny_qwen_dir / "preprocessor_config.json").read_text())
    assert (pre["patch_size"], pre["merge_size"]) == (16, 2)
    n_params = sum(p.numel() for p in tiny.model.parameters())
    assert 100_000 < n_params < 1_000_000


def test_tokenizer_round_trips_any_text(tiny: QwenVL) -> None:
    text = '{"strategy": "yield", "why": "Fußgänger läuft — 歩行者"}\n1: cut-in'
    ids = tiny.tokenizer.encode(text, add_special_tokens=False)
    assert tiny.tokenizer.decode(ids) == text
    # the special tokens are single ids, never split
    assert tiny.tokenizer.encode("<|im_start|>", add_special_tokens=False) == [
        tiny.tokenizer.convert_tokens_to_ids("<|im_start|>")
    ]


def test_build_is_offline_and_deterministic(
    tiny_qwen_dir: Path, tmp_path: Path, no_network: list
) -> None:
    again = build_tiny_qwen3_vl(tmp_path / "a", seed=0)
    other = build_tiny_qwen3_vl(tmp_path / "b", seed=1)
    same = (again / "model.safetensors").read_bytes() == (
        tiny_qwen_dir / "model.safetensors"
    ).read_bytes()
    assert same
    assert (other / "model.safetensors").read_bytes() != (again / "model.safetensors").read_bytes()
    assert (again / "tokenizer.json").read_text() == (tiny_qwen_dir / "tokenizer.json").read_text()
    QwenVL.load(again).generate(frames(1), "hi", max_new_tokens=2)
    assert no_network == []


def test_generates_for_three_frames_deterministically(tiny: QwenVL) -> None:
    clip = frames(3, (128, 96))
    a = tiny.generate(clip, "Is any agent behaving anomalously?", system="You watch traffic.")
    b = tiny.generate(clip, "Is any agent behaving anomalously?", system="You watch traffic.")
    assert isinstance(a, str)
    assert a == b
    short = tiny.generate_ids(clip, "Is any agent behaving anomalously?", max_new_tokens=3)
    longer = tiny.generate_ids(clip, "Is any agent behaving anomalously?", max_new_tokens=8)
    assert 1 <= len(short) <= 3
    assert longer[: len(short)] == short


def test_generate_without_images_and_other_sizes(tiny: QwenVL) -> None:
    assert isinstance(tiny.generate([], "Say something.", max_new_tokens=4), str)
    mixed = frames(1, (64, 64)) + frames(1, (320, 240), seed=1)
    assert isinstance(tiny.generate(mixed, "Compare.", max_new_tokens=4), str)


def test_load_errors_name_the_problem(tmp_path: Path, tiny_qwen_dir: Path) -> None:
    with pytest.raises(VLMError, match="not a directory"):
        QwenVL.load(tmp_path / "missing")
    with pytest.raises(VLMError, match=r"lacks config\.json"):
        QwenVL.load(tmp_path)
    with pytest.raises(VLMError, match=r"adapter_config\.json"):
        QwenVL.load(tiny_qwen_dir, adapter_path=tmp_path)
    with pytest.raises(VLMError, match="unknown dtype"):
        QwenVL.load(tiny_qwen_dir, dtype="float8")


def test_bfloat16_load_generates(tiny_qwen_dir: Path) -> None:
    model = QwenVL.load(tiny_qwen_dir, dtype="bfloat16", max_pixels=64 * 64)
    assert next(model.model.parameters()).dtype.__repr__() == "torch.bfloat16"
    assert isinstance(model.generate(frames(2), "Look.", max_new_tokens=3), str)
