"""Reading the project's torch checkpoints: one error that names the file, for every model."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def load_weights_only(path: Path, error: type[Exception]) -> Any:
    """``torch.load`` of tensors and plain containers only (never arbitrary pickles), on the CPU.

    A file torch cannot read (truncated, not torch's format, or holding objects that
    ``weights_only`` refuses) raises ``error`` with the path and the first line of torch's
    reason: its own message runs to a paragraph of advice that does not apply here.
    """
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        lines = str(exc).strip().splitlines()
        why = lines[0] if lines else type(exc).__name__
        raise error(f"{path}: not a readable torch checkpoint ({why})") from exc
