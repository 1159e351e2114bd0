"""A trainer's default output is the shipped checkpoint in the checkout only."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.checkout import ShippedCheckpointError, default_output, in_checkout


def test_a_checkout_needs_both_its_git_and_its_project_file(tmp_path: Path) -> None:
    assert not in_checkout(tmp_path)
    (tmp_path / ".git").write_text("gitdir: elsewhere\n")  # a worktree's .git is a file
    assert not in_checkout(tmp_path)
    (tmp_path / "pyproject.toml").write_text("[project]\n")
    assert in_checkout(tmp_path)


def test_the_default_output_is_the_shipped_file_in_a_checkout_only(tmp_path: Path) -> None:
    shipped = tmp_path / "pkg" / "model.pt"
    site = tmp_path / "site-packages"
    with pytest.raises(ShippedCheckpointError, match=r"--out is required.*EAMP_X=FILE"):
        default_output(shipped, "EAMP_X", root=site)
    checkout = tmp_path / "checkout"
    (checkout / ".git").mkdir(parents=True)
    (checkout / "pyproject.toml").write_text("[project]\n")
    assert default_output(shipped, "EAMP_X", root=checkout) == shipped
