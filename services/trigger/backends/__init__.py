"""Registry of gate backends: one module each, chosen by name in settings.

Entries are imported lazily, so selecting ``openai`` never imports torch. A new backend is
a new module with a :class:`GateBackend` subclass that has ``from_settings(settings)``,
plus one line here or a call to :func:`register_backend`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.trigger.backends.base import GateBackend
    from services.trigger.settings import TriggerSettings

_BUILTIN: dict[str, str] = {
    "compact": "services.trigger.backends.compact:CompactGate",
    "hf-vlm": "services.trigger.backends.hf_vlm:HFVLMGate",
    "openai": "services.trigger.backends.openai:OpenAIGate",
}
_EXTRA: dict[str, Callable[[TriggerSettings], GateBackend]] = {}


class UnknownBackendError(ValueError):
    pass


def register_backend(name: str, factory: Callable[[TriggerSettings], GateBackend]) -> None:
    _EXTRA[name] = factory


def known_backends() -> list[str]:
    return sorted({*_BUILTIN, *_EXTRA})


def build_backend(name: str, settings: TriggerSettings) -> GateBackend:
    """Construct the backend ``name`` from settings; unknown names list the known ones."""
    if name in _EXTRA:
        return _EXTRA[name](settings)
    target = _BUILTIN.get(name)
    if target is None:
        raise UnknownBackendError(
            f"unknown gate backend {name!r} (EAMP_TRIGGER_BACKEND); known: {known_backends()}"
        )
    module, _, attr = target.partition(":")
    cls = getattr(importlib.import_module(module), attr)
    return cls.from_settings(settings)
