"""Strategy backends, registered by name.

Every module in this package that defines a :class:`~services.strategy.backends.base.Backend`
subclass decorated with :func:`register` is found automatically: adding a backend is adding a
file. Modules import heavy libraries inside ``load`` only.
"""

from __future__ import annotations

import importlib
import pkgutil

from services.strategy.backends.base import (
    Backend,
    BackendAnswer,
    BackendContext,
    BackendError,
    BackendNotLoadedError,
    StrategyInput,
)

_REGISTRY: dict[str, type[Backend]] = {}
_discovered = False


class UnknownBackendError(KeyError):
    """A backend name that is not registered; the message lists the known ones."""

    def __str__(self) -> str:
        return str(self.args[0])


def register(cls: type[Backend]) -> type[Backend]:
    """Class decorator: make ``cls`` available under ``cls.name``."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"backend name {cls.name!r} registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def _discover() -> None:
    global _discovered
    if _discovered:
        return
    for info in pkgutil.iter_modules(__path__):
        if info.name != "base":
            importlib.import_module(f"{__name__}.{info.name}")
    _discovered = True


def known_backends() -> list[str]:
    _discover()
    return sorted(_REGISTRY)


def backend_class(name: str) -> type[Backend]:
    """The class registered as ``name``, or UnknownBackendError listing the known names."""
    _discover()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownBackendError(
            f"unknown backend {name!r}; known: {', '.join(known_backends())}"
        ) from None


__all__ = [
    "Backend",
    "BackendAnswer",
    "BackendContext",
    "BackendError",
    "BackendNotLoadedError",
    "StrategyInput",
    "UnknownBackendError",
    "backend_class",
    "known_backends",
    "register",
]
