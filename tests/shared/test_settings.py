"""Settings come from the environment, are validated, and default to loopback only."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from shared.settings import BusSettings, ZenohSettings


def test_defaults_are_loopback_without_multicast(monkeypatch) -> None:
    for k in ("EAMP_ZENOH__MODE", "EAMP_ZENOH__CONNECT", "EAMP_ZENOH__MULTICAST"):
        monkeypatch.delenv(k, raising=False)
    z = BusSettings().zenoh
    assert z.mode == "client"
    assert z.connect == ["tcp/127.0.0.1:7447"]
    assert z.multicast is False
    assert z.listen == []


def test_env_overrides(monkeypatch) -> None:
    monkeypatch.setenv("EAMP_ZENOH__CONNECT", '["tcp/zenoh:7447"]')
    monkeypatch.setenv("EAMP_ZENOH__NAMESPACE", "eamp/robot7")
    z = BusSettings().zenoh
    assert z.connect == ["tcp/zenoh:7447"]
    assert z.namespace == "eamp/robot7"


def test_bad_mode_is_an_error(monkeypatch) -> None:
    monkeypatch.setenv("EAMP_ZENOH__MODE", "broker")
    with pytest.raises(ValidationError, match="mode"):
        BusSettings()


def test_typo_in_nested_settings_is_an_error() -> None:
    with pytest.raises(ValidationError, match="conect"):
        ZenohSettings(conect=["tcp/127.0.0.1:1"])


def test_zenoh_config_has_multicast_off() -> None:
    conf = ZenohSettings().to_config()
    assert "false" in conf.get_json("scouting/multicast/enabled")
