"""Out-of-tree extensions: modules named in ``EAMP_PLUGINS`` are imported when a service
starts, so their registrations (a strategy ``@register`` backend, a trigger
``register_backend``) exist before the service looks its backend up by name. A researcher's
gate or strategy backend then needs no edit of this package."""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import traceback
from collections.abc import Mapping
from pathlib import Path

ENV = "EAMP_PLUGINS"


class PluginError(ImportError):
    """A module named in EAMP_PLUGINS did not import; the message names it and why."""


def plugin_names(environ: Mapping[str, str] | None = None) -> list[str]:
    """The module names in ``EAMP_PLUGINS`` (comma-separated, blanks ignored)."""
    env = os.environ if environ is None else environ
    return [n.strip() for n in env.get(ENV, "").split(",") if n.strip()]


def load_plugins(environ: Mapping[str, str] | None = None) -> list[str]:
    """Import every module of ``EAMP_PLUGINS`` (once; Python caches imports); their names."""
    names = plugin_names(environ)
    if names:
        _working_directory_last()
    for name in names:
        try:
            module = importlib.import_module(name)
        except Exception as exc:  # a plugin's own error too: the service must not start half
            raise PluginError(f"{ENV}: module {name!r} did not import ({_why(exc, name)})") from exc
        if shadowed := _shadowed_file(name, module):
            print(
                f"warning: {ENV}: {name!r} is {getattr(module, '__file__', None) or 'built in'}, "
                f"not {shadowed} in the working directory, which is searched last: rename yours",
                file=sys.stderr,
            )
    return names


def _shadowed_file(name: str, module: object) -> Path | None:
    """The working directory's file of that name when another module of the name won (a
    top-level name only: a package's module there may be a checkout's own copy)."""
    if "." in name:
        return None
    beside = Path.cwd() / f"{name}.py"
    got = getattr(module, "__file__", None)
    if beside.is_file() and (got is None or Path(got).resolve() != beside.resolve()):
        return beside
    return None


def _working_directory_last() -> None:
    """Put the working directory at the end of ``sys.path`` if it is not on it: a plug-in
    beside the user is found (the console script and ``python -P`` leave it out), and
    nothing there shadows an installed package."""
    if not {"", os.getcwd()} & set(sys.path):
        sys.path.append(os.getcwd())


def source_file(module: str) -> str | None:
    """The path of a module's source file, found without importing the module itself (its
    parent packages are imported) where :func:`load_plugins` would import it; None when
    there is none or the lookup fails (a parent package that raises raises here again)."""
    _working_directory_last()
    try:
        spec = importlib.util.find_spec(module)
    except Exception:
        return None
    origin = spec.origin if spec is not None else None
    return origin if origin and Path(origin).is_file() else None


def _why(exc: Exception, name: str) -> str:
    """What went wrong: not found (where it must be), or what its code raised and where."""
    missing = isinstance(exc, ModuleNotFoundError) and exc.name is not None
    if missing and (name == exc.name or name.startswith(f"{exc.name}.")):
        return (
            f"{type(exc).__name__}: {exc}; it must be importable from the service's working "
            "directory or PYTHONPATH"
        )
    where = ""
    if isinstance(exc, SyntaxError) and exc.filename:
        where = f" at {exc.filename}:{exc.lineno}"
    elif tb := traceback.extract_tb(exc.__traceback__):
        origin = source_file(name)  # the plug-in's own line that led to it, else the deepest
        own = [f for f in tb if f.filename == origin]
        frame = own[-1] if own else tb[-1]
        where = f" at {frame.filename}:{frame.lineno}"
    return f"it raised {type(exc).__name__}: {exc}{where}"


def load_plugins_or_exit() -> None:
    """:func:`load_plugins` for a service entry point: a plugin that does not import prints
    one ``error:`` line on stderr and exits with status 2."""
    try:
        load_plugins()
    except PluginError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
