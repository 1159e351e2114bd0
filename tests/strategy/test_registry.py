"""Every registered backend: named, typed, and failing to load with a reason, never a crash."""

from __future__ import annotations

import pytest

from services.strategy.backends import (
    BackendContext,
    UnknownBackendError,
    backend_class,
    known_backends,
)
from services.strategy.config import StrategySettings


def test_unknown_names_list_the_known_ones():
    with pytest.raises(UnknownBackendError) as exc:
        backend_class("gpt-9")
    assert str(exc.value) == "unknown backend 'gpt-9'; known: compact, hf-lora, teacher"


@pytest.mark.parametrize("name", known_backends())
async def test_backend_without_its_resources_is_not_loaded_with_a_reason(name, tmp_path):
    from services.strategy.engine import StrategyEngine

    settings = StrategySettings(
        backend=name,
        checkpoint_path=tmp_path / "none.pt",
        model_path=None,
        teacher={"base_url": "", "model": ""},
        bus=False,
    )
    cls = backend_class(name)
    assert cls.name == name and cls.kind in ("student", "teacher") and cls.description
    engine = StrategyEngine(settings)
    await engine.start()
    try:
        info = engine.readiness()
        assert info["ready"] is False and info["reason"]
        assert isinstance(engine.backends[name].ctx, BackendContext)
    finally:
        await engine.stop()


def test_fallback_must_differ_and_exist():
    from services.strategy.engine import check_names

    with pytest.raises(ValueError, match="is the selected backend itself"):
        check_names(StrategySettings(backend="compact", fallback="compact", bus=False))
    with pytest.raises(UnknownBackendError, match="known: compact"):
        check_names(StrategySettings(backend="teacher", fallback="oracle", bus=False))
    assert StrategySettings(
        backend="teacher", fallback="compact", preload=["hf-lora"], bus=False
    ).backends_to_load() == ["teacher", "compact", "hf-lora"]
