"""The ``eamp`` command line.

Subcommands live next to the code they drive (``services/world/cli.py`` ...). This module
only assembles them from the :data:`COMMANDS` table, importing each lazily-light module
(heavy libraries such as torch or casadi are imported inside the commands, never here).
"""

from __future__ import annotations

import importlib
import os
from typing import Any

import typer

from eamp import __version__
from shared.cli import CommandLine, HelpedTyper

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

app = CommandLine(
    help="EAMP: event-adaptive motion planning over Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    sigterm_interrupts=True,
)
bench_app = HelpedTyper(
    help="Benchmarks: print figures (--json for machines).", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")

GROUP_HELP = {
    "train": "Train the project's models: the trigger's gate and the strategy students.",
    "dataset": "Build the physically verified distillation dataset and its outcome tables.",
}

# (group or "" for top level, command name, "module:function"). A group whose name matches a
# typer.Typer object ("module:app") is mounted as a sub-application.
COMMANDS: list[tuple[str, str, str]] = [
    ("", "up", "eamp.launch:up"),
    ("", "router", "eamp.launch:router"),
    ("bench", "bus", "eamp.bench_bus:bench_bus"),
    ("bench", "mpc", "services.controller.bench:bench_mpc"),
    ("train", "gate", "services.trigger.train:gate"),
    ("train", "student", "eamp.distill.cli:train_student"),
    ("dataset", "build", "eamp.distill.cli:dataset_build"),
    ("dataset", "outcomes", "eamp.distill.cli:dataset_outcomes"),
    ("dataset", "reverify", "eamp.distill.cli:dataset_reverify"),
    ("bench", "exp1", "eamp.distill.cli:bench_exp1"),
    ("bench", "trigger", "services.trigger.bench:bench_trigger"),
    ("bench", "strategy", "services.strategy.bench:bench_strategy"),
    ("", "scenario", "services.world.cli:app"),
    ("bench", "world", "services.world.bench:bench_world"),
    ("", "run", "eamp.experiments.run:run"),
    ("bench", "exp2", "eamp.experiments.bench:bench_exp2"),
    ("bench", "exp3", "eamp.experiments.bench:bench_exp3"),
    ("bench", "compare", "eamp.experiments.compare:bench_compare"),
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"eamp {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
) -> None:
    """EAMP command line."""


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


_groups: dict[str, HelpedTyper] = {"bench": bench_app}
for group, name, target in COMMANDS:
    obj = _load(target)
    if isinstance(obj, typer.Typer):
        app.add_typer(obj, name=name)
        continue
    if group and group not in _groups:
        _groups[group] = HelpedTyper(no_args_is_help=True, help=GROUP_HELP.get(group))
        app.add_typer(_groups[group], name=group)
    (_groups[group] if group else app).command(name)(obj)


if __name__ == "__main__":
    app()
