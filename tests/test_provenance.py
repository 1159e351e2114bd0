"""The code version recorded with every result names EAMP's code, not a repository around it;
the numeric platform names what rounds its floats."""

from __future__ import annotations

import os
import subprocess
from importlib import metadata
from pathlib import Path

import pytest

import eamp.provenance as provenance


def test_a_checkout_is_described_by_git_in_its_own_directory() -> None:
    if not (provenance.ROOT / ".git").exists():
        pytest.skip("not run from a git checkout (an sdist, say)")
    described = subprocess.run(
        ["git", "describe", "--always", "--dirty"],
        cwd=provenance.ROOT,
        capture_output=True,
        text=True,
    ).stdout.strip()
    assert described and provenance.code_version() == described


def test_an_install_inside_someone_elses_repository_gives_the_package_version(
    tmp_path: Path, monkeypatch
) -> None:
    # a venv in a researcher's own project: git there would describe their commit
    git = ["git", "-c", "user.name=r", "-c", "user.email=r@example.org"]
    subprocess.run([*git, "init", "-q", str(tmp_path)], check=True)
    subprocess.run([*git, "-C", str(tmp_path), "commit", "-q", "--allow-empty", "-m", "mine"])
    site = tmp_path / ".venv" / "lib" / "site-packages"
    site.mkdir(parents=True)
    monkeypatch.setattr(provenance, "ROOT", site)
    assert provenance.code_version() == f"eamp-{metadata.version('eamp')}"


def test_the_platform_names_the_vector_unit_torch_dispatches_to() -> None:
    """Read from the CPU's flags (no torch import in the process that records it), it must
    agree with torch's own answer, and follow ATEN_CPU_CAPABILITY as torch does."""
    import subprocess
    import sys

    from eamp.provenance import numeric_platform, platform_label

    code = "import torch; print(torch.backends.cpu.get_cpu_capability())"
    for env in ({}, {"ATEN_CPU_CAPABILITY": "default"}):
        got = subprocess.run(
            [sys.executable, "-c", code],
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        plat = numeric_platform({**os.environ, **env})
        assert plat["cpu"] == got, env
    assert plat["ATEN_CPU_CAPABILITY"] == "default"  # a kernel-picking variable is recorded
    assert "ATEN_CPU_CAPABILITY=default" in platform_label(plat)
    assert platform_label(None) == "unknown"
