"""Shared vision-language-model layer: remote clients (OpenAI-compatible, Gemini), local Qwen3-VL
inference and LoRA training, and a tiny offline Qwen3-VL for tests.

Only the light parts are re-exported here; torch/transformers/peft load when you import
`shared.vlm.qwen`, `shared.vlm.lora` or `shared.vlm.tiny` and call into them.
"""

from shared.vlm.errors import (
    VLMBadResponse,
    VLMConnectionError,
    VLMError,
    VLMHTTPError,
    VLMTimeout,
    VLMTruncated,
)
from shared.vlm.gemini import GeminiClient
from shared.vlm.openai_chat import OpenAIChatClient

__all__ = [
    "GeminiClient",
    "OpenAIChatClient",
    "VLMBadResponse",
    "VLMConnectionError",
    "VLMError",
    "VLMHTTPError",
    "VLMTimeout",
    "VLMTruncated",
]
