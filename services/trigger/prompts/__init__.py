"""Editable prompt files of the trigger; ``pcset.txt`` is the shipped PC-SET prompt."""

from __future__ import annotations

from pathlib import Path


class PromptError(ValueError):
    pass


def load_prompt(path: Path) -> str:
    """The prompt text of ``path``; a missing or empty file is a clear error."""
    p = Path(path)
    if not p.is_file():
        raise PromptError(f"prompt file {p} not found (EAMP_TRIGGER_PROMPT_FILE)")
    text = p.read_text(encoding="utf-8").strip()
    if not text:
        raise PromptError(f"prompt file {p} is empty")
    return text
