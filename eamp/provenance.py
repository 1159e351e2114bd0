"""What produced a result or a dataset: the code's version, recorded beside it."""

from __future__ import annotations

import subprocess
from importlib import metadata

from shared.checkout import ROOT, in_checkout


def code_version() -> str:
    """``git describe`` of EAMP's own checkout; an installed package's version
    (``eamp-0.1.0``) when it is not one, since git would describe whatever repository the
    environment happens to sit in; ``unknown`` when neither says."""
    if in_checkout(ROOT):
        try:
            out = subprocess.run(
                ["git", "describe", "--always", "--dirty"],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=10,
            )
            if described := out.stdout.strip():
                return described
        except (OSError, subprocess.SubprocessError):
            pass
    try:
        return f"eamp-{metadata.version('eamp')}"
    except metadata.PackageNotFoundError:
        return "unknown"
