"""What a chat model wraps around its answer, taken off before the strict parsers read it."""

from __future__ import annotations

import re

# a reasoning model's thoughts (Qwen3 on vLLM or Ollama with thinking on) before the answer
_THINK = re.compile(r"^\s*<think>.*?</think>", re.DOTALL | re.IGNORECASE)
# one pair of code fences, with any language tag (```json, ```JSON, ```text)
_FENCE = re.compile(r"^```[A-Za-z0-9_-]*[ \t]*\n?(?P<body>.*?)\n?```$", re.DOTALL)


def answer_body(text: str) -> str:
    """``text`` without a leading ``<think>...</think>`` block and one pair of code fences,
    stripped; anything else around the answer is left for the parser to refuse."""
    s = _THINK.sub("", text, count=1).strip()
    fenced = _FENCE.match(s)
    return fenced.group("body").strip() if fenced else s
