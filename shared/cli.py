"""The base of every command line (``eamp`` and each ``python -m services.NAME``).

A run that fails on the user's input or environment ends in one ``error:`` line, not a
traceback: a missing optional dependency (with the extra that brings it), a value one of the
project's own checks refused (its own error classes: where a pydantic model validates the
user's input, the project wraps the error in one), a file that cannot be read or written, a
bus that cannot be opened. Anything else is a bug and keeps its traceback, a bare pydantic
``ValidationError`` included. ``EAMP_TRACEBACK=1`` shows the traceback of every error.
"""

from __future__ import annotations

import inspect
import os
import signal
import sys
from collections.abc import Callable
from typing import Any, NoReturn

import typer

from shared.extras import missing_extra

OWN_PACKAGES = ("eamp", "services", "shared")
# raised by the project's own code for what it was given, not by a bug (exit 2), and for
# what the environment did not provide (exit 1)
INPUT_ERRORS = (ValueError, LookupError, ImportError)
RUNTIME_ERRORS = (
    "BusUnavailableError",
    "StackError",
    "MissingModelError",
    "CheckpointError",
    "BenchError",
)


def _own(exc: BaseException) -> bool:
    return type(exc).__module__.split(".", 1)[0] in OWN_PACKAGES


def _text(exc: BaseException) -> str:
    if isinstance(exc, LookupError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        return exc.args[0]  # str(KeyError) would quote the message
    return str(exc) or type(exc).__name__


def one_line(exc: BaseException) -> tuple[str, int] | None:
    """``(message, exit status)`` for an error of the user's input or environment; None for
    anything else (a bug: its traceback is shown)."""
    if (why := missing_extra(exc)) is not None:
        return why, 2
    if isinstance(exc, OSError) and exc.filename is not None:
        where = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 else "")
        return f"{exc.strerror or type(exc).__name__}: {where}", 1
    if _own(exc) and type(exc).__name__ in RUNTIME_ERRORS:
        return _text(exc), 1
    if _own(exc) and isinstance(exc, INPUT_ERRORS):
        return _text(exc), 2
    return None


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # the Ctrl-C path: every command already stops its children there


def _default_sigterm_in_child() -> None:
    """A forked child (a multiprocessing pool's worker) gets the default action back:
    Pool.terminate() sends SIGTERM and expects it to die, not to raise in its queue code."""
    if signal.getsignal(signal.SIGTERM) is _interrupt:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


os.register_at_fork(after_in_child=_default_sigterm_in_child)


#: the largest seed: seeds travel as signed 64-bit integers (msgpack) and seed numpy
MAX_SEED = 2**63 - 1


def check_seed(value: int | None) -> int | None:
    """A seed option's check. Not typer's ``max=``, whose 19-digit range fills the help."""
    if value is not None and not 0 <= value <= MAX_SEED:
        raise typer.BadParameter(f"a seed is an integer from 0 to 2**63-1, not {value}")
    return value


def as_help(doc: str | None) -> str | None:
    """A docstring as command help, each paragraph on one line. Typer keeps the line breaks
    of the later paragraphs, so a terminal narrower than the source wraps every source line
    again, mid-sentence. A paragraph that starts with ``\\b`` (click's "as written") is kept."""
    if not doc:
        return doc
    paragraphs = inspect.cleandoc(doc).split("\n\n")
    return "\n\n".join(
        p if p.startswith("\b") else " ".join(line.strip() for line in p.splitlines())
        for p in paragraphs
    )


class HelpedTyper(typer.Typer):
    """A Typer app whose help is :func:`as_help` of the docstrings and texts it is given, in
    click's plain layout: typer's rich tables cut an option's name or a path in its help short
    with an ellipsis in an 80-column terminal, and plain text wraps instead."""

    def __init__(self, *args: Any, help: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("rich_markup_mode", None)
        kwargs.setdefault("short_help", _summary(help))
        super().__init__(*args, help=as_help(help), **kwargs)

    def command(self, name: str | None = None, *, help: str | None = None, **kwargs: Any):
        register = super().command

        def decorator(f: Callable[..., Any]) -> Callable[..., Any]:
            text = as_help(help or f.__doc__)
            kwargs.setdefault("short_help", _summary(text))
            return register(name, help=text, **kwargs)(f)

        return decorator


def _summary(text: str | None) -> str | None:
    """The first paragraph, whole: click would cut a listing's summary at about 45 characters
    ("until..."), where an explicit one is wrapped."""
    return as_help(text).split("\n\n", 1)[0] if text else None


class CommandLine(HelpedTyper):
    """A Typer app whose user-facing failures end in one ``error:`` line. With
    ``sigterm_interrupts``, SIGTERM is handled as Ctrl-C, so the processes a command started
    are stopped too (the default action would end it at once and orphan them)."""

    def __init__(self, *args: Any, sigterm_interrupts: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sigterm_interrupts = sigterm_interrupts

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.sigterm_interrupts:
            signal.signal(signal.SIGTERM, _interrupt)
        try:
            return super().__call__(*args, **kwargs)
        except Exception as exc:
            said = None if os.environ.get("EAMP_TRACEBACK") else one_line(exc)
            if said is None:
                raise
            message, status = said
            print(f"error: {message}", file=sys.stderr)
            raise SystemExit(status) from None


def fail(message: str, status: int = 2) -> NoReturn:
    """End a command with one plain ``error:`` line (no markup, no wrapping: a path in it
    stays whole), as :class:`CommandLine` ends the errors it catches."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(status)


#: the --check option of every service (``shared.settings.print_checked`` prints the result)
CHECK_HELP = (
    "check the options, the environment and what the service loads before it joins the bus "
    "(scenario, models, solver), print the settings as JSON and exit; no bus. Exit status 2 "
    "if anything is wrong, a misspelt EAMP_ variable of the service included"
)
