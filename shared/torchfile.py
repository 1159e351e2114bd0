"""Reading the project's torch checkpoints: one error that names the file, for every model."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

ANSI = re.compile(r"\x1b\[[0-9;]*m")


def load_weights_only(path: Path, error: type[Exception]) -> Any:
    """``torch.load`` of tensors and plain containers only (never arbitrary pickles), on the CPU.

    A file torch cannot read (truncated, not torch's format, or holding objects that
    ``weights_only`` refuses) raises ``error`` with the path and torch's reason in one line:
    its own message runs to a paragraph of advice, part of it to load the file unsafely.
    """
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise error(f"{path}: not a readable torch checkpoint ({_reason(exc)})") from exc


def _reason(exc: Exception) -> str:
    """The part of torch's message that says why, in one line (no advice, no ANSI escapes)."""
    text = ANSI.sub("", str(exc)).strip()
    if "WeightsUnpickler error:" in text:  # weights_only's unpickler stopped
        why = " ".join(
            text.split("WeightsUnpickler error:", 1)[1].split("Check the doc")[0].split()
        )
        if why.startswith("Unsupported global:"):  # an object that is not a tensor
            name = why.removeprefix("Unsupported global:").split(" was not")[0].strip()
            return "it holds objects other than tensors and plain containers: " + name.removeprefix(
                "GLOBAL "
            )
        if why.startswith("Unsupported operand"):  # bytes that are no pickle torch wrote
            return f"not a file torch.save wrote: {why.split('. ')[0]}"
        return why.split(". ")[0] or type(exc).__name__
    first = text.splitlines()[0] if text else type(exc).__name__
    return first.split(". ")[0]
