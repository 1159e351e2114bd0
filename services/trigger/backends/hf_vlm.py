"""``hf-vlm``: a local Qwen3-VL (the paper's Qwen3-VL-2B-Instruct) through shared.vlm.

The 3 clip frames go in as 3 images with the prompt from the prompt file; the answer is
parsed strictly (:mod:`services.trigger.parse`). An unparseable answer is raw 0, counted
in ``stats["unparseable"]`` and logged. Generation runs in a worker thread.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import TYPE_CHECKING

from services.trigger.backends.base import GateBackend, GateResult
from services.trigger.clip import Clip
from services.trigger.prompts import load_prompt

if TYPE_CHECKING:
    from services.trigger.settings import TriggerSettings


class HFVLMGate(GateBackend):
    name = "hf-vlm"

    def __init__(
        self,
        model_path: Path,
        prompt: str,
        adapter_path: Path | None = None,
        max_new_tokens: int = 32,
        torch_threads: int = 1,
        *,
        dtype: str = "float32",
        max_pixels: int | None = None,
        device: str = "auto",
    ) -> None:
        super().__init__()
        import torch

        from shared.vlm.qwen import QwenVL

        torch.set_num_threads(torch_threads)
        self.prompt = prompt
        self.max_new_tokens = max_new_tokens
        self.vlm = QwenVL.load(
            model_path, adapter_path=adapter_path, dtype=dtype, max_pixels=max_pixels, device=device
        )
        self.last_answer = ""

    @classmethod
    def from_settings(cls, s: TriggerSettings) -> HFVLMGate:
        if s.hf_model_path is None:
            raise ValueError("backend hf-vlm needs EAMP_TRIGGER_HF_MODEL_PATH (a local directory)")
        return cls(
            s.hf_model_path,
            load_prompt(s.prompt_file),
            s.hf_adapter_path,
            s.max_new_tokens,
            s.torch_threads,
            dtype=s.hf_dtype,
            max_pixels=s.hf_max_pixels,
            device=s.hf_device,
        )

    def judge(self, clip: Clip) -> GateResult:
        images = [f.to_pil() for f in clip.frames]
        answer = self.vlm.generate(images, self.prompt, max_new_tokens=self.max_new_tokens)
        return self._from_answer(answer)

    async def evaluate(self, clip: Clip) -> GateResult:
        try:
            return await asyncio.to_thread(self.judge, clip)
        except Exception as exc:  # a model failure must not stop the service
            return self._unusable("error", f"{type(exc).__name__}: {exc}")
