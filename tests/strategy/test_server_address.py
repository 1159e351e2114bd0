"""Which listening addresses count as this machine only (the strategy warns about the rest
when no API token is set)."""

from __future__ import annotations

import pytest

from services.strategy.server import only_local


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"])
def test_loopback_is_local(host: str) -> None:
    assert only_local(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.5", "strategy", "example.org"])
def test_every_other_address_may_be_reached_from_elsewhere(host: str) -> None:
    assert not only_local(host)
