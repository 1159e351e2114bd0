"""Whether EAMP runs from its own checkout or from an installed package.

Trainers default to writing the shipped checkpoints. In the checkout that is the documented
rebuild (`make student`, `eamp train gate`); in an installed package the same default would
overwrite a file inside site-packages, so there the caller must say where to write.
"""

from __future__ import annotations

from pathlib import Path

# the checkout (or site-packages directory) that holds the project's packages
ROOT = Path(__file__).resolve().parent.parent


def in_checkout(root: Path | None = None) -> bool:
    """True in EAMP's own git checkout (a clone, or a worktree whose ``.git`` is a file)."""
    root = ROOT if root is None else root
    return (root / ".git").exists() and (root / "pyproject.toml").is_file()


class ShippedCheckpointError(ValueError):
    """A trainer was asked to overwrite the installed package's shipped checkpoint."""


def default_output(shipped: Path, setting: str, root: Path | None = None) -> Path:
    """``shipped`` in the checkout; outside it, an error that says to pass ``--out`` and
    how to serve the result (``setting``, the service's environment variable)."""
    if in_checkout(root):
        return shipped
    raise ShippedCheckpointError(
        "--out is required outside EAMP's checkout: EAMP is installed as a package, and the "
        f"default would overwrite its shipped checkpoint {shipped}. Pass --out FILE, then "
        f"serve it with {setting}=FILE"
    )
