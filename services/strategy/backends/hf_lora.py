"""``hf-lora``: a local Qwen3-VL plus a PEFT LoRA adapter (shared.vlm.qwen), strict parsing."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from services.strategy.backends import register
from services.strategy.backends.base import (
    BackendAnswer,
    BackendError,
    BackendNotLoadedError,
    StrategyInput,
    ThreadedBackend,
)
from services.strategy.parsing import AnswerError, parse_strategy_text
from services.strategy.prompt import WORD_ANSWER, PromptError, StrategyPrompt

if TYPE_CHECKING:
    from PIL import Image

log = logging.getLogger("eamp.strategy.hf_lora")


def vlm_request(
    prompt: StrategyPrompt, inp: StrategyInput, system: str | None = None
) -> tuple[list[Image.Image], str, str | None]:
    """(images, user prompt, system) exactly as this backend sends them to the VLM.

    The student sees the newest front frame only, as the paper's pi_sem(s | I_t, x_t, P)
    does; a clip is for the teacher. On the bus no clip comes, and LoRA training builds its
    samples with this too, so train and serve prompts are identical.
    """
    images = [inp.image.image]
    return images, prompt.render(inp.ego, inp.description, WORD_ANSWER), system


@register
class HFLoraBackend(ThreadedBackend):
    name = "hf-lora"
    kind = "student"
    description = (
        "Qwen3-VL from a local path + PEFT LoRA adapter, prompted with the strategy prompt"
    )

    def load_sync(self) -> None:
        s = self.ctx.settings
        if s.model_path is None:
            raise BackendNotLoadedError("hf-lora needs a model path: set EAMP_STRATEGY_MODEL_PATH")
        try:
            self.prompt = StrategyPrompt.load(s.prompt_path)
        except PromptError as exc:
            raise BackendNotLoadedError(str(exc)) from exc
        import torch

        from shared.vlm.errors import VLMError
        from shared.vlm.qwen import QwenVL

        torch.set_num_threads(s.torch_threads)
        try:
            self.vlm = QwenVL.load(
                s.model_path,
                adapter_path=s.adapter_path,
                dtype=s.hf_dtype,
                max_pixels=s.hf_max_pixels,
                device=s.hf_device,
            )
        except (VLMError, OSError, ValueError) as exc:
            raise BackendNotLoadedError(f"hf-lora could not load {s.model_path}: {exc}") from exc
        from shared.vlm.qwen import adapter_digest

        # as the compact student's "name@digest": the digest says which adapter file answered
        adapter = (
            f"+{s.adapter_path.name}@{adapter_digest(s.adapter_path)}" if s.adapter_path else ""
        )
        self.model_name = f"{s.model_path.name}{adapter}"

    def answer_text(self, inp: StrategyInput) -> str:
        """The model's raw answer to ``inp``: the request of :func:`vlm_request`, with the
        configured system prompt (``EAMP_STRATEGY_HF_SYSTEM``)."""
        from shared.vlm.errors import VLMError

        s = self.ctx.settings
        images, text, system = vlm_request(self.prompt, inp, s.hf_system)
        try:
            return self.vlm.generate(images, text, system=system, max_new_tokens=s.max_new_tokens)
        except VLMError as exc:
            raise BackendError(f"hf-lora generation failed: {exc}") from exc

    def decide_sync(self, inp: StrategyInput) -> BackendAnswer:
        raw = self.answer_text(inp)
        try:
            parsed = parse_strategy_text(raw)
        except AnswerError as exc:
            log.warning("hf-lora answer rejected: %s", exc, extra={"fields": {"raw": raw[:300]}})
            raise BackendError(f"hf-lora answer rejected: {exc}") from exc
        return BackendAnswer(
            strategy=parsed.strategy,
            confidence=1.0 if parsed.confidence is None else parsed.confidence,
            rationale=f"hf-lora answered {raw.strip()[:80]!r}",
            model=self.model_name,
        )
