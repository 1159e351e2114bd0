"""Out-of-tree extensions: modules named in ``EAMP_PLUGINS`` are imported when a service
starts, so their registrations (a strategy ``@register`` backend, a trigger
``register_backend``) exist before the service looks its backend up by name. A researcher's
gate or strategy backend then needs no edit of this package."""

from __future__ import annotations

import importlib
import os
from collections.abc import Mapping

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
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as exc:  # a plugin's own error too: the service must not start half
            raise PluginError(
                f"{ENV}: module {name!r} did not import ({type(exc).__name__}: {exc}); it must "
                "be importable from the service's working directory or PYTHONPATH"
            ) from exc
    return names


def load_plugins_or_exit() -> None:
    """:func:`load_plugins` for a service entry point: a plugin that does not import prints
    one ``error:`` line on stderr and exits with status 2."""
    import sys

    try:
        load_plugins()
    except PluginError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
