"""The eamp CLI: help, version, and the protocol doc in step with the messages."""

from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from eamp import __version__
from eamp.cli import app
from eamp.protocol_doc import DOC, render

runner = CliRunner()


def test_help_lists_commands() -> None:
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("up", "router", "bench"):
        assert cmd in res.output


def test_version() -> None:
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0
    assert __version__ in res.output


def test_python_dash_m_eamp() -> None:
    out = subprocess.run([sys.executable, "-m", "eamp", "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "bench" in out.stdout


def test_protocol_doc_matches_messages() -> None:
    text = DOC.read_text()
    assert render(text) == text, "docs/protocol.md is stale: run python -m eamp.protocol_doc"
