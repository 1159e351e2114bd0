"""Which pip extra provides an optional dependency: a base install (``pip install eamp``)
that runs a command needing one gets a line that says what to install, not a traceback."""

from __future__ import annotations

import sys
from typing import Any

import typer

# top-level module -> the extras of pyproject.toml that bring it
EXTRA_OF = {
    "casadi": "controller",
    "matplotlib": "world",
    "torch": "trigger, strategy",
    "transformers": "trigger, strategy",
    "tokenizers": "trigger, strategy",
    "httpx": "trigger, strategy",
    "peft": "strategy",
    "fastapi": "strategy",
    "uvicorn": "strategy",
}


def missing_extra(exc: BaseException) -> str | None:
    """What to install for a ModuleNotFoundError of an optional dependency; None otherwise."""
    if not isinstance(exc, ModuleNotFoundError) or not exc.name:
        return None
    top = exc.name.split(".", 1)[0]
    if exc.name != top or top not in EXTRA_OF:  # a submodule missing: the package is there
        return None
    return (
        f"{top} is not installed: it comes with the extra(s) {EXTRA_OF[top]} of eamp; "
        "install them all with pip install 'eamp[all]' (in a checkout: make setup)"
    )


class CommandLine(typer.Typer):
    """A Typer app whose run ends in one ``error:`` line (exit 2) when an optional
    dependency is missing."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return super().__call__(*args, **kwargs)
        except ModuleNotFoundError as exc:
            if (why := missing_extra(exc)) is None:
                raise
            print(f"error: {why}", file=sys.stderr)
            raise SystemExit(2) from None
