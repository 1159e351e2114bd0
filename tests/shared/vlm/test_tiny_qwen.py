"""The tiny Qwen3-VL builds offline, deterministically, and runs through QwenVL like real ones."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from shared.vlm import VLMError
from shared.vlm.qwen import QwenVL
from shared.vlm.tiny import SPECIAL_TOKENS, build_tiny_qwen3_vl
from tests.shared.vlm.helpers import frames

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
    from shared.vlm.qwen import build_inputs

    text_only = build_inputs(tiny.tokenizer, tiny.image_processor, [], "Say something.")
    assert "pixel_values" not in text_only and int(text_only["mm_token_type_ids"].sum()) == 0
    assert 1 <= len(tiny.generate_ids([], "Say something.", max_new_tokens=4)) <= 4
    mixed = frames(1, (64, 64)) + frames(1, (320, 240), seed=1)
    inputs = build_inputs(tiny.tokenizer, tiny.image_processor, mixed, "Compare.")
    grid = inputs["image_grid_thw"].tolist()
    assert len(grid) == 2 and grid[0][1] * grid[0][2] < grid[1][1] * grid[1][2]  # one per image
    merge = tiny.image_processor.merge_size
    pads = sum(t * h * w for t, h, w in grid) // (merge * merge)
    assert int(inputs["mm_token_type_ids"].sum()) == pads  # every image got its own pad block
    assert 1 <= len(tiny.generate_ids(mixed, "Compare.", max_new_tokens=4)) <= 4


def test_load_errors_name_the_problem(tmp_path: Path, tiny_qwen_dir: Path) -> None:
    with pytest.raises(VLMError, match="does not exist"):
        QwenVL.load(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(VLMError, match="not a directory"):
        QwenVL.load(tmp_path / "file")
    with pytest.raises(VLMError, match=r"lacks config\.json"):
        QwenVL.load(tmp_path)
    with pytest.raises(VLMError, match="unknown dtype"):
        QwenVL.load(tiny_qwen_dir, dtype="float8")


def test_a_model_that_is_not_qwen3_vl_is_named(tmp_path: Path, tiny_qwen_dir: Path) -> None:
    """transformers would load a Qwen2-VL too, and answer from another chat format."""
    other = tmp_path / "qwen2-vl"
    shutil.copytree(tiny_qwen_dir, other)
    config = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**config, "model_type": "qwen2_vl"}))
    with pytest.raises(VLMError, match=r"holds a 'qwen2_vl' model.*Qwen3-VL"):
        QwenVL.load(other)


def test_adapter_errors_name_the_adapter(
    tmp_path: Path, tiny_qwen_dir: Path, tiny_qwen_lora_dir: Path, caplog
) -> None:
    with pytest.raises(VLMError, match=r"adapter path .*missing does not exist"):
        QwenVL.load(tiny_qwen_dir, adapter_path=tmp_path / "missing")
    with pytest.raises(VLMError, match=r"adapter_config\.json"):
        QwenVL.load(tiny_qwen_dir, adapter_path=tmp_path)
    bare = tmp_path / "no-weights"
    bare.mkdir()
    shutil.copy(tiny_qwen_lora_dir / "adapter_config.json", bare)
    with pytest.raises(VLMError, match="no-weights has no weights"):
        QwenVL.load(tiny_qwen_dir, adapter_path=bare)
    # a base of another width: torch's per-tensor report becomes one line naming the adapter
    from transformers import AutoConfig, AutoModelForImageTextToText

    wider = tmp_path / "wider"
    shutil.copytree(tiny_qwen_dir, wider)
    config = AutoConfig.from_pretrained(str(wider), local_files_only=True)
    config.text_config.intermediate_size *= 2
    AutoModelForImageTextToText.from_config(config).save_pretrained(str(wider))
    with pytest.raises(VLMError, match=r"does not fit the model .*another base .*tensors differ"):
        QwenVL.load(wider, adapter_path=tiny_qwen_lora_dir)
    # the same shapes under another config: it loads, and says the base is not its own
    edited = tmp_path / "edited"
    shutil.copytree(tiny_qwen_dir, edited)
    config = json.loads((edited / "config.json").read_text())
    (edited / "config.json").write_text(json.dumps({**config, "eamp_edited": True}, indent=1))
    with caplog.at_level("WARNING", logger="shared.vlm.qwen"):
        QwenVL.load(edited, adapter_path=tiny_qwen_lora_dir)
    assert "trained on a base whose config.json differs" in caplog.text


def test_bfloat16_load_generates(tiny_qwen_dir: Path) -> None:
    model = QwenVL.load(tiny_qwen_dir, dtype="bfloat16", max_pixels=64 * 64)
    assert next(model.model.parameters()).dtype.__repr__() == "torch.bfloat16"
    assert isinstance(model.generate(frames(2), "Look.", max_new_tokens=3), str)


def test_loads_a_real_style_checkpoint_directory(tiny_qwen_dir: Path, tmp_path: Path) -> None:
    """Real Qwen3-VL directories name the fast processor and ship video/chat-template files."""
    import shutil

    real = tmp_path / "real-style"
    shutil.copytree(tiny_qwen_dir, real)
    (real / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "size": {"longest_edge": 16777216, "shortest_edge": 65536},
                "patch_size": 16,
                "temporal_patch_size": 2,
                "merge_size": 2,
                "image_mean": [0.5, 0.5, 0.5],
                "image_std": [0.5, 0.5, 0.5],
                "processor_class": "Qwen3VLProcessor",
                "image_processor_type": "Qwen2VLImageProcessorFast",
            }
        )
    )
    (real / "video_preprocessor_config.json").write_text(
        json.dumps({"patch_size": 16, "video_processor_type": "Qwen3VLVideoProcessor"})
    )
    (real / "chat_template.json").write_text(json.dumps({"chat_template": "{{ messages }}"}))
    vlm = QwenVL.load(real)
    assert vlm.image_processor.patch_size == 16 and vlm.image_processor.merge_size == 2
    from shared.vlm.qwen import build_inputs

    grid = build_inputs(vlm.tokenizer, vlm.image_processor, frames(1), "x")["image_grid_thw"]
    _t, h, w = grid[0].tolist()
    assert h * w * 16 * 16 >= 65536  # the checkpoint's minimum area is respected
    capped = QwenVL.load(real, max_pixels=128 * 96)
    grid = build_inputs(capped.tokenizer, capped.image_processor, frames(1), "x")["image_grid_thw"]
    assert grid[0].tolist() == [1, 6, 8]
    assert isinstance(capped.generate(frames(3), "Anything odd?", max_new_tokens=3), str)
