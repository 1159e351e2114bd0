"""What a chat model wraps around its answer, taken off before the strict parsers read it."""

from __future__ import annotations

import re

# a reasoning model's thoughts (Qwen3 on vLLM or Ollama with thinking on) before the answer
_THINK = re.compile(r"^\s*<think>.*?</think>", re.DOTALL | re.IGNORECASE)
# one pair of code fences: a language tag (```json, ```JSON, ```text) only where a line
# break follows it, or json/text and a space, so that a one-line ```0``` or ```yield```
# keeps its answer
_FENCE = re.compile(
    r"^```(?:(?i:json|text)[ \t]+|[A-Za-z0-9_-]+[ \t]*\n|[ \t]*\n?)(?P<body>.*?)\n?```$",
    re.DOTALL,
)


def answer_body(text: str) -> str:
    """``text`` without a leading ``<think>...</think>`` block and one pair of code fences,
    stripped; anything else around the answer is left for the parser to refuse."""
    s = _THINK.sub("", text, count=1).strip()
    fenced = _FENCE.match(s)
    return fenced.group("body").strip() if fenced else s
