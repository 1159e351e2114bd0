"""LoRA training on the tiny Qwen3-VL: loss falls, adapters only on LM projections, seeded,
early stopping keeps the best epoch, and the saved adapter reloads with identical outputs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

from shared.vlm import VLMError
from shared.vlm.lora import LORA_TARGET_REGEX, METRICS_FILE, VLSample, train_lora
from shared.vlm.qwen import QwenVL, build_inputs
from shared.vlm.tiny import tiny_samples

EXPECTED_MODULES = sorted(
    f"model.language_model.layers.{i}.{m}"
    for i in range(2)
    for m in [f"self_attn.{p}_proj" for p in "qkvo"]
    + [f"mlp.{p}_proj" for p in ("gate", "up", "down")]
)


def _loss(model: QwenVL, samples: list[VLSample]) -> float:
    total, tokens = 0.0, 0
    with torch.no_grad():
        for s in samples:
            b = build_inputs(
                model.tokenizer, model.image_processor, s.images, s.prompt, s.system, s.answer
            )
            n = int((b["labels"][:, 1:] != -100).sum())
            total += float(model.model(**b).loss) * n
            tokens += n
    return total / tokens


def test_loss_goes_down_and_metrics_are_saved(tiny_qwen_dir: Path, tiny_qwen_lora_dir: Path):
    metrics = json.loads((tiny_qwen_lora_dir / METRICS_FILE).read_text())
    assert metrics["epochs_run"] == len(metrics["train_loss"]) == len(metrics["val_loss"])
    assert metrics["train_loss"][-1] < metrics["train_loss"][0]
    train = tiny_samples(9, seed=0)
    base_loss = _loss(QwenVL.load(tiny_qwen_dir), train)
    tuned = QwenVL.load(tiny_qwen_dir, adapter_path=tiny_qwen_lora_dir)
    tuned_loss = _loss(tuned, train)
    assert tuned_loss < 0.5 * base_loss
    # the reloaded adapter is exactly the one the trainer evaluated
    assert tuned_loss == pytest.approx(metrics["final_train_loss"], rel=1e-5, abs=1e-6)
    best = metrics["best_epoch"]
    assert metrics["final_val_loss"] == pytest.approx(metrics["val_loss"][best - 1], rel=1e-5)


def test_adapters_only_on_language_model_projections(tiny_qwen_lora_dir: Path) -> None:
    config = json.loads((tiny_qwen_lora_dir / "adapter_config.json").read_text())
    assert config["target_modules"] == LORA_TARGET_REGEX
    with safe_open(str(tiny_qwen_lora_dir / "adapter_model.safetensors"), "pt") as f:
        keys = list(f.keys())
    assert keys and not any("visual" in k for k in keys)
    modules = sorted({re.sub(r"^base_model\.model\.|\.lora_[AB]\.weight$", "", k) for k in keys})
    assert modules == EXPECTED_MODULES
    metrics = json.loads((tiny_qwen_lora_dir / METRICS_FILE).read_text())
    assert metrics["adapted_modules"] == EXPECTED_MODULES
    assert 0 < metrics["trainable_params"] < metrics["total_params"] // 5


def test_reload_gives_identical_outputs_and_differs_from_base(
    tiny_qwen_dir: Path, tiny_qwen_lora_dir: Path
) -> None:
    s = tiny_samples(3, seed=5)[0]
    a = QwenVL.load(tiny_qwen_dir, adapter_path=tiny_qwen_lora_dir)
    b = QwenVL.load(tiny_qwen_dir, adapter_path=tiny_qwen_lora_dir)
    base = QwenVL.load(tiny_qwen_dir)
    inputs = build_inputs(a.tokenizer, a.image_processor, s.images, s.prompt, s.system)
    with torch.no_grad():
        la, lb, l0 = (m.model(**inputs).logits for m in (a, b, base))
    assert torch.equal(la, lb)
    assert not torch.allclose(la, l0, atol=1e-3)
    assert a.generate_ids(s.images, s.prompt, s.system, 8) == b.generate_ids(
        s.images, s.prompt, s.system, 8
    )


def test_same_seed_same_run_and_progress_bar(tiny_qwen_dir: Path, tmp_path: Path, capsys):
    samples = tiny_samples(3, seed=2)
    kw = dict(epochs=2, lr=5e-3, rank=4, alpha=8, num_threads=1)
    r1 = train_lora(tiny_qwen_dir, samples, tmp_path / "a", seed=3, progress=True, **kw)
    assert "LoRA" in capsys.readouterr().err
    r2 = train_lora(tiny_qwen_dir, samples, tmp_path / "b", seed=3, progress=False, **kw)
    r3 = train_lora(tiny_qwen_dir, samples, tmp_path / "c", seed=4, progress=False, **kw)
    assert r1.train_loss == r2.train_loss
    assert r1.train_loss != r3.train_loss
    assert r1.val_loss == [] and r1.final_val_loss is None
    w = "adapter_model.safetensors"
    assert (tmp_path / "a" / w).read_bytes() == (tmp_path / "b" / w).read_bytes()


def test_early_stopping_keeps_the_best_epoch(tiny_qwen_dir: Path, tmp_path: Path) -> None:
    train = tiny_samples(6, seed=0)
    for s in train:
        s.answer = "stop"
    # validation asks for the opposite answer: the more it learns "stop", the worse val gets
    val = [VLSample(s.images, s.prompt, "overtake", s.system) for s in tiny_samples(3, seed=1)]
    report = train_lora(
        tiny_qwen_dir, train, tmp_path, epochs=6, lr=5e-3, rank=4, alpha=8, seed=0,
        val_samples=val, patience=1, progress=False, num_threads=1,
    )  # fmt: skip
    assert report.stopped_early
    assert report.epochs_run < 6
    assert report.val_loss[report.best_epoch - 1] == min(report.val_loss)
    assert report.final_val_loss == pytest.approx(min(report.val_loss), rel=1e-5)


def test_bad_arguments_are_refused(tiny_qwen_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(VLMError, match="at least one sample"):
        train_lora(tiny_qwen_dir, [], tmp_path, epochs=1, lr=1e-3, rank=2, alpha=4, seed=0)
    bad = [VLSample([], "q", "")]
    with pytest.raises(VLMError, match="sample 0 has an empty answer"):
        train_lora(tiny_qwen_dir, bad, tmp_path, epochs=1, lr=1e-3, rank=2, alpha=4, seed=0)
    with pytest.raises(VLMError, match="does not exist"):
        train_lora(tmp_path / "nope", bad, tmp_path, epochs=1, lr=1e-3, rank=2, alpha=4, seed=0)
