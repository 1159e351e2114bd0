"""The eamp CLI: help, version, and the protocol doc in step with the messages."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer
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


def _leaves(cmd, path: tuple[str, ...] = ("eamp",)):
    subs = getattr(cmd, "commands", None)
    if not subs:
        yield path, cmd
        return
    for name, sub in subs.items():
        yield from _leaves(sub, (*path, name))


def _service_commands():
    import importlib

    for name in ("world", "trigger", "strategy", "controller"):
        cli = importlib.import_module(f"services.{name}.__main__").cli
        yield (f"python -m services.{name}",), typer.main.get_command(cli)


def test_every_help_paragraph_is_one_line_for_the_terminal_to_wrap() -> None:
    """A listing shows each command's first paragraph and --help all of them; typer keeps a
    line break inside a paragraph, so an 80-column terminal broke the source's lines again,
    mid-sentence. Every command of eamp and of each service, in every paragraph."""
    leaves = [*_leaves(typer.main.get_command(app)), *_service_commands()]
    assert len(leaves) > 19  # every group is walked, not only the root, and the services
    broken = [
        " ".join(path)
        for path, cmd in leaves
        for paragraph in (cmd.help or "").split("\n\n")
        if "\n" in paragraph
    ]
    assert broken == [], f"a paragraph over several lines: {broken}"
    assert any("\n\n" in (cmd.help or "") for _, cmd in leaves)  # paragraphs stay apart


def test_help_in_80_columns_names_every_option_whole_and_every_summary() -> None:
    """Typer's rich tables cut a long option name (`--release-after-event…`) or a path in
    its help short in an 80-column terminal; the plain layout wraps them instead."""
    root = typer.main.get_command(app)
    for path, cmd in _leaves(root):
        res = runner.invoke(app, [*path[1:], "--help"], env={"COLUMNS": "80"})
        assert res.exit_code == 0, (path, res.output)
        assert "…" not in res.output, (path, res.output)
        words = set(re.findall(r"--[\w-]+", res.output))
        for param in cmd.params:
            for opt in param.opts:
                if opt.startswith("--"):
                    assert opt in words, (path, opt)
    listing = " ".join(runner.invoke(app, ["--help"], env={"COLUMNS": "80"}).output.split())
    for name, sub in root.commands.items():  # whole, not cut at "..."
        assert f"{name} {sub.get_short_help_str(limit=1000)}" in listing


@pytest.mark.parametrize("seed", ["-1", str(2**63)])
def test_a_seed_out_of_range_is_refused_by_the_option(seed: str) -> None:
    res = runner.invoke(app, ["scenario", "show", "logistics-easy", "--seed", seed])
    assert res.exit_code == 2
    assert "a seed is an integer from 0 to 2**63-1" in " ".join(res.output.split())
    res = runner.invoke(app, ["run", "--help"], env={"COLUMNS": "200"})
    assert "9223372036854775807" not in res.output  # (the range is not in the help)


def test_version() -> None:
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0
    assert __version__ in res.output


def test_python_dash_m_eamp() -> None:
    out = subprocess.run([sys.executable, "-m", "eamp", "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "bench" in out.stdout


def test_ctrl_c_while_the_cli_imports_exits_130_in_one_line(monkeypatch, capsys) -> None:
    """The first second of every ``eamp`` command is imports: a Ctrl-C there ends like one
    later on (exit 130), not with an import traceback."""
    import importlib.abc

    from eamp.__main__ import main

    class Interrupted(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "eamp.cli":
                raise KeyboardInterrupt
            return None

    monkeypatch.delitem(sys.modules, "eamp.cli")
    monkeypatch.setattr(sys, "meta_path", [Interrupted(), *sys.meta_path])
    with pytest.raises(SystemExit) as exc:
        try:
            main()
        except KeyboardInterrupt:  # (uncaught, it would stop the whole test session)
            pytest.fail("a Ctrl-C during the imports escaped main()")
    assert exc.value.code == 130 and capsys.readouterr().err == "interrupted\n"
    scripts = Path(__file__).resolve().parent.parent / "pyproject.toml"
    assert 'eamp = "eamp.__main__:main"' in scripts.read_text()  # the console script too


def test_protocol_doc_matches_messages() -> None:
    text = DOC.read_text()
    assert render(text) == text, "docs/protocol.md is stale: run python -m eamp.protocol_doc"


def _commands(text: str, prefix: str) -> list[list[str]]:
    """The ``eamp`` command lines of a shell text, continuations joined, comments cut."""
    joined = re.sub(r"\\\n\s*", " ", text)
    lines = (line.split("#")[0].split() for line in joined.splitlines())
    return [["eamp", *words[1:]] for words in lines if words and words[0] == prefix]


def test_make_student_runs_the_readme_chain_and_each_command_parses() -> None:
    """The README's ten commands (and exp1), ``make student`` and the CLI must not drift apart."""
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = readme.split("`make student` runs them", 1)[1].split("```bash", 1)[1]
    documented = _commands(block.split("```", 1)[0], "eamp")
    dry = subprocess.run(
        ["make", "-n", "-s", "student", "VENV=.venv"], cwd=root, capture_output=True, text=True
    )
    assert dry.returncode == 0, dry.stderr
    assert _commands(dry.stdout, ".venv/bin/eamp") == documented
    assert len(documented) == 11
    group = typer.main.get_command(app)
    for words in documented:
        args, cmd, ctx = words[1:], group, None
        while hasattr(cmd, "get_command"):  # a group (typer vendors its own click)
            name = args.pop(0)
            ctx = cmd.make_context(name, [], parent=ctx, resilient_parsing=True)
            cmd = cmd.get_command(ctx, name)
            assert cmd is not None, f"no command {name!r} in {' '.join(words)}"
        # raises on an unknown option or a bad value
        cmd.make_context(words[-1], args, parent=ctx, resilient_parsing=False)


BLOCKED = """
import runpy, sys
sys.modules[sys.argv[1]] = None  # as if the extra that brings it were not installed
module, sys.argv = sys.argv[2], sys.argv[2:]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


@pytest.mark.parametrize(
    ("blocked", "argv", "extra"),
    [
        ("httpx", ["eamp", "run", "--scenario", "logistics-easy", "--method", "eamp"], "trigger"),
        ("casadi", ["services.controller", "--build-solver"], "controller"),
    ],
)
def test_a_missing_extra_is_one_line_that_says_what_to_install(
    blocked: str, argv: list[str], extra: str, tmp_path
) -> None:
    # a base install (pip install eamp, no extras) running a command that needs one
    cmd = [sys.executable, "-c", BLOCKED, blocked, *argv]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    assert f"error: {blocked} is not installed: it comes with the extra(s) " in p.stderr
    assert extra in p.stderr and "pip install 'eamp[all]'" in p.stderr


def test_the_extras_table_matches_pyproject() -> None:
    import tomllib

    from shared.extras import EXTRA_OF

    deps = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())
    extras = deps["project"]["optional-dependencies"]
    brings: dict[str, set[str]] = {}
    for extra, reqs in extras.items():
        if extra in ("all", "dev"):
            continue
        for req in reqs:
            name = re.split(r"[<>=!~\[ ]", req, maxsplit=1)[0]
            brings.setdefault(name, set()).add(extra)
    assert {m: set(e.split(", ")) for m, e in EXTRA_OF.items()} == brings


def test_a_missing_submodule_of_an_installed_package_is_not_called_a_missing_extra() -> None:
    from shared.extras import missing_extra

    assert missing_extra(ModuleNotFoundError("x", name="casadi")) is not None
    assert missing_extra(ModuleNotFoundError("x", name="matplotlib.no_backend")) is None
    assert missing_extra(ModuleNotFoundError("x", name="my_module")) is None
