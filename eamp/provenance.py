"""What produced a result or a dataset: the code's version, recorded beside it."""

from __future__ import annotations

import subprocess
from pathlib import Path


def code_version() -> str:
    """``git describe`` of the working tree, or ``unknown`` (not a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
