"""Shared test fixtures beyond the bus: stand-in cloud VLM servers and the tiny offline Qwen3-VL.

Loaded as a pytest plugin by tests/conftest.py; heavy imports happen inside fixtures only.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from tests.support.standins import GeminiStandin, OpenAIStandin


@pytest.fixture(scope="session")
def _openai_server() -> Iterator[OpenAIStandin]:
    from tests.support.standins import OpenAIStandin

    with OpenAIStandin() as server:
        yield server


@pytest.fixture(scope="session")
def _gemini_server() -> Iterator[GeminiStandin]:
    from tests.support.standins import GeminiStandin

    with GeminiStandin() as server:
        yield server


@pytest.fixture
def openai_standin(_openai_server: OpenAIStandin) -> OpenAIStandin:
    """A real OpenAI-compatible server on loopback (`.base_url` ends in /v1), reset per test."""
    _openai_server.reset()
    return _openai_server


@pytest.fixture
def gemini_standin(_gemini_server: GeminiStandin) -> GeminiStandin:
    """A real Gemini generateContent HTTP server on loopback (`.base_url`), reset per test."""
    _gemini_server.reset()
    return _gemini_server


@pytest.fixture(scope="session")
def tiny_qwen_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random Qwen3-VL checkpoint directory (seed 0), built once per session, offline."""
    from shared.vlm.tiny import build_tiny_qwen3_vl

    return build_tiny_qwen3_vl(tmp_path_factory.mktemp("tiny-qwen3-vl"), seed=0)


@pytest.fixture(scope="session")
def tiny_qwen_lora_dir(tiny_qwen_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A LoRA adapter directory for `tiny_qwen_dir`, trained for a few seeded epochs on
    `shared.vlm.tiny.tiny_samples` (its `lora_metrics.json` holds the losses)."""
    from shared.vlm.lora import train_lora
    from shared.vlm.tiny import tiny_samples

    out = tmp_path_factory.mktemp("tiny-qwen3-vl-lora")
    train_lora(
        tiny_qwen_dir,
        tiny_samples(9, seed=0),
        out,
        epochs=4,
        lr=5e-3,
        rank=8,
        alpha=16,
        seed=0,
        val_samples=tiny_samples(3, seed=1),
        progress=False,
        num_threads=1,
    )
    return out
