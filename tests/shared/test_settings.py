"""Settings come from the environment, are validated, and default to loopback only."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from shared.settings import (
    BusSettings,
    SettingsError,
    ZenohSettings,
    build_settings,
    csv_list,
    settings_or_exit,
)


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


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        ("tcp/127.0.0.1:7447", ["tcp/127.0.0.1:7447"]),
        ("tcp/127.0.0.1:1, tcp/127.0.0.1:2", ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]),
        ('["tcp/127.0.0.1:3"]', ["tcp/127.0.0.1:3"]),
    ],
)
def test_bus_endpoints_from_env_may_be_bare(monkeypatch, raw: str, expected: list[str]) -> None:
    """One endpoint, as most users type it, not only the JSON list (which gave a traceback)."""
    monkeypatch.setenv("EAMP_ZENOH__CONNECT", raw)
    monkeypatch.setenv("EAMP_ZENOH__LISTEN", raw)
    z = BusSettings().zenoh
    assert z.connect == expected and z.listen == expected


def test_a_broken_json_endpoint_list_names_the_variable(monkeypatch) -> None:
    from services.world.settings import WorldSettings
    from shared.settings import SettingsError, build_settings

    monkeypatch.setenv("EAMP_ZENOH__CONNECT", "[tcp/127.0.0.1:7447")
    with pytest.raises(SettingsError, match=r"EAMP_ZENOH__CONNECT.*JSON list"):
        build_settings(WorldSettings)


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


@pytest.mark.parametrize(
    ("raw", "expected"),
    [("a, b,,c", ["a", "b", "c"]), ("", []), ("  ", []), ('["a", "b"]', ["a", "b"])],
)
def test_csv_list_accepts_commas_json_and_empty(raw: str, expected: list[str]) -> None:
    assert csv_list(raw) == expected
    assert csv_list(["x"]) == ["x"]  # non-strings pass through to the field's own validation


@pytest.mark.parametrize(
    ("module", "cls", "env", "field"),
    [
        ("services.world.settings", "WorldSettings", "EAMP_WORLD_WAIT_FOR", "wait_for"),
        (
            "services.controller.settings",
            "ControllerSettings",
            "EAMP_CONTROLLER_UPSTREAM",
            "upstream",
        ),
        ("services.strategy.config", "StrategySettings", "EAMP_STRATEGY_PRELOAD", "preload"),
    ],
)
def test_list_settings_read_csv_and_json_from_env(monkeypatch, module, cls, env, field) -> None:
    import importlib

    settings_cls = getattr(importlib.import_module(module), cls)
    monkeypatch.setenv(env, "trigger, strategy")
    assert getattr(settings_cls(), field) == ["trigger", "strategy"]
    monkeypatch.setenv(env, '["trigger"]')
    assert getattr(settings_cls(), field) == ["trigger"]
    monkeypatch.setenv(env, "")
    assert getattr(settings_cls(), field) == []


def test_trigger_kinds_from_env_are_validated(monkeypatch) -> None:
    from services.trigger.settings import TriggerSettings

    monkeypatch.setenv("EAMP_TRIGGER_KINDS", "cut_in,jaywalk")
    assert [k.value for k in TriggerSettings().kinds] == ["cut_in", "jaywalk"]
    monkeypatch.setenv("EAMP_TRIGGER_KINDS", "cut_in,flying_saucer")
    with pytest.raises(ValidationError, match="kinds"):
        TriggerSettings()


def test_build_settings_names_each_bad_field_and_its_variable(monkeypatch) -> None:
    from services.controller.settings import ControllerSettings

    monkeypatch.setenv("EAMP_CONTROLLER_LOCKSTEP_WAIT_S", "soon")
    with pytest.raises(SettingsError) as info:
        build_settings(ControllerSettings, hold_s=-1.0)
    msg = str(info.value)
    assert "hold_s (EAMP_CONTROLLER_HOLD_S)" in msg and "-1.0" in msg
    assert "lockstep_wait_s (EAMP_CONTROLLER_LOCKSTEP_WAIT_S)" in msg and "'soon'" in msg
    monkeypatch.delenv("EAMP_CONTROLLER_LOCKSTEP_WAIT_S")
    with pytest.raises(SettingsError, match=r"zenoh\.mode \(EAMP_ZENOH__MODE\).*'broker'"):
        build_settings(ControllerSettings, zenoh={"mode": "broker"})
    assert build_settings(ControllerSettings, hold_s=2.0).hold_s == 2.0


def test_build_settings_never_echoes_a_secret(monkeypatch) -> None:
    from services.strategy.config import StrategySettings

    monkeypatch.setenv("EAMP_STRATEGY_TEACHER", '{"api_key": "sk-very-secret", "retries": "x"}')
    with pytest.raises(SettingsError) as info:
        build_settings(StrategySettings)
    assert "teacher.retries (EAMP_STRATEGY_TEACHER__RETRIES)" in str(info.value)
    assert "sk-very-secret" not in str(info.value)
    monkeypatch.setenv("EAMP_STRATEGY_TEACHER", '{"api_key": ["sk-very-secret"]}')
    with pytest.raises(SettingsError, match=r"teacher\.api_key") as info:
        build_settings(StrategySettings)
    assert "sk-very-secret" not in str(info.value)


def test_an_option_not_given_leaves_the_environment_value(monkeypatch) -> None:
    from services.controller.settings import ControllerSettings

    monkeypatch.setenv("EAMP_CONTROLLER_HOLD_S", "4.5")
    assert build_settings(ControllerSettings, hold_s=None).hold_s == 4.5
    assert build_settings(ControllerSettings, hold_s=1.0).hold_s == 1.0


def test_settings_or_exit_prints_one_line_and_exits_2(monkeypatch, capsys) -> None:
    monkeypatch.setenv("EAMP_ZENOH__MODE", "bogus")
    with pytest.raises(SystemExit) as exc:
        settings_or_exit(BusSettings)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: bad BusSettings") and "EAMP_ZENOH__MODE" in err
    assert err.count("\n") == 1


def test_a_service_prefixed_bus_variable_is_refused_not_silently_used(monkeypatch) -> None:
    from services.controller.settings import ControllerSettings

    monkeypatch.setenv("EAMP_ZENOH__NAMESPACE", "eamp/robot7")
    assert build_settings(ControllerSettings).zenoh.namespace == "eamp/robot7"
    # it would have replaced the whole block, namespace included
    monkeypatch.setenv("EAMP_CONTROLLER_ZENOH__CONNECT", '["tcp/127.0.0.1:7448"]')
    with pytest.raises(SettingsError, match=r"EAMP_CONTROLLER_ZENOH__CONNECT.*EAMP_ZENOH__"):
        build_settings(ControllerSettings)


def test_a_misspelt_service_setting_is_named_with_the_closest_one(monkeypatch, capsys) -> None:
    """pydantic-settings ignores a variable that names no field: a typo went unnoticed."""
    from services.controller.settings import ControllerSettings
    from shared.settings import build_settings, unknown_settings

    monkeypatch.setenv("EAMP_CONTROLLER_SOLVR", "ipopt")
    monkeypatch.setenv("EAMP_CONTROLLER_BACKOF__SPEED_MPS", "1")
    monkeypatch.setenv("EAMP_CONTROLLER_LOG_LEVEL", "INFO")  # a setting (inherited)
    monkeypatch.setenv("EAMP_CONTROLLER_BACKOFF__SPEED_MPS", "0.4")  # nested, spelt right
    monkeypatch.setenv("EAMP_CONTROLLER_JIT_CACHE_DIR", "/tmp/x")  # read by the solver build
    monkeypatch.setenv("EAMP_ZENOH_CONNECT", "tcp/127.0.0.1:7447")  # the bus, one "_" short
    monkeypatch.setenv("EAMP_ZENOH__MODE", "client")  # spelt right
    found = dict(unknown_settings(ControllerSettings))
    assert found == {
        "EAMP_CONTROLLER_BACKOF__SPEED_MPS": "EAMP_CONTROLLER_BACKOFF",
        "EAMP_CONTROLLER_SOLVR": "EAMP_CONTROLLER_SOLVER",
        "EAMP_ZENOH_CONNECT": "EAMP_ZENOH__CONNECT",
    }
    assert dict(unknown_settings(BusSettings)) == {"EAMP_ZENOH_CONNECT": "EAMP_ZENOH__CONNECT"}
    build_settings(ControllerSettings)
    err = capsys.readouterr().err
    assert "EAMP_CONTROLLER_SOLVR is not a ControllerSettings setting" in err
    assert "did you mean EAMP_CONTROLLER_SOLVER?" in err


@pytest.mark.parametrize(
    ("module", "cls", "var"),
    [
        ("services.trigger.settings", "TriggerSettings", "EAMP_TRIGGER_LATENCY"),
        ("services.controller.settings", "ControllerSettings", "EAMP_CONTROLLER_HOLD_S"),
        (
            "services.controller.settings",
            "ControllerSettings",
            "EAMP_CONTROLLER_BACKOFF__SPEED_MPS",
        ),
        ("services.strategy.config", "StrategySettings", "EAMP_STRATEGY_PAPER_LATENCY__TEACHER_MS"),
        ("services.world.settings", "WorldSettings", "EAMP_WORLD_EPISODE_TIME_LIMIT_S"),
    ],
)
def test_a_non_finite_setting_is_refused_by_name(monkeypatch, module, cls, var) -> None:
    """``inf`` parses as a float: as a latency it made every trigger event invalid, as a
    back-off speed every back-off command."""
    import importlib

    from shared.settings import SettingsError, build_settings

    settings_cls = getattr(importlib.import_module(module), cls)
    for bad in ("inf", "nan"):
        monkeypatch.setenv(var, bad)
        with pytest.raises(SettingsError, match=rf"{var}.*finite"):
            build_settings(settings_cls)


def test_a_key_read_with_its_newline_is_one_word_and_a_key_with_a_space_is_refused(
    monkeypatch,
) -> None:
    # an HTTP client refuses such a header, and its error would print the key
    from services.strategy.config import StrategySettings
    from services.trigger.settings import TriggerSettings

    monkeypatch.setenv("EAMP_STRATEGY_TEACHER__API_KEY", "sk-SECRET123\n")
    monkeypatch.setenv("EAMP_TRIGGER_OPENAI_API_KEY", " sk-SECRET123\r\n")
    monkeypatch.setenv("EAMP_API_TOKEN", "t0k\n")
    s = build_settings(StrategySettings)
    assert s.teacher.api_key.get_secret_value() == "sk-SECRET123"
    assert s.api_token is not None and s.api_token.get_secret_value() == "t0k"
    assert build_settings(TriggerSettings).openai_api_key.get_secret_value() == "sk-SECRET123"
    monkeypatch.setenv("EAMP_STRATEGY_TEACHER__API_KEY", "sk-SECRET 123")
    with pytest.raises(SettingsError, match=r"teacher\.api_key .*a key is one word") as info:
        build_settings(StrategySettings)
    assert "SECRET" not in str(info.value)
    # a blank token is no "no token": that would turn the REST check off
    monkeypatch.delenv("EAMP_STRATEGY_TEACHER__API_KEY")
    monkeypatch.setenv("EAMP_API_TOKEN", "\n")
    with pytest.raises(
        SettingsError, match=r"^bad StrategySettings: EAMP_API_TOKEN \(EAMP_API_TOKEN\)"
    ):
        build_settings(StrategySettings)
    monkeypatch.setenv("EAMP_API_TOKEN", "")
    assert build_settings(StrategySettings).api_token is None  # empty: unset, as before
    monkeypatch.delenv("EAMP_API_TOKEN")
    monkeypatch.setenv("API_TOKEN", "another-programs")  # not ours: no prefix
    assert build_settings(StrategySettings).api_token is None
    monkeypatch.setenv("EAMP_STRATEGY_API_TOKEN", "t1k")  # the prefix of every other setting
    assert build_settings(StrategySettings).api_token.get_secret_value() == "t1k"
    assert (
        StrategySettings(api_token="t2k").api_token.get_secret_value() == "t2k"
    )  # by name in code


def test_credentials_in_an_endpoint_url_are_refused_and_not_echoed(monkeypatch) -> None:
    from services.strategy.config import StrategySettings
    from services.trigger.settings import TriggerSettings

    # a password may hold "/", "#" or a space: none of it may reach the message
    for url in ("http://proxyuser:SECRET123@127.0.0.1:9/v1", "http://u:SE/CRET123#x@h:9/v1"):
        monkeypatch.setenv("EAMP_STRATEGY_TEACHER__BASE_URL", url)
        monkeypatch.setenv("EAMP_TRIGGER_OPENAI_BASE_URL", url)
        for cls in (StrategySettings, TriggerSettings):
            with pytest.raises(SettingsError, match=r"base_url .*has an '@' in it") as info:
                build_settings(cls)
            assert "CRET123" not in str(info.value) and "http://***@" in str(info.value)


def test_a_mistyped_secret_field_is_named_without_its_value(monkeypatch) -> None:
    from services.strategy.config import StrategySettings

    monkeypatch.setenv("EAMP_STRATEGY_TEACHER__API_KY", "sk-SECRET123")
    with pytest.raises(SettingsError, match=r"teacher\.api_ky .*Extra inputs") as info:
        build_settings(StrategySettings)
    assert "SECRET123" not in str(info.value)


def test_secret_names_are_whole_words_and_limits_are_not_secrets() -> None:
    from shared.settings import is_secret_name

    for name in ("EAMP_STRATEGY_TEACHER__API_KEY", "EAMP_API_TOKEN", "APIKEY", "credentials"):
        assert is_secret_name(name), name
    for name in ("EAMP_STRATEGY_TEACHER__MAX_TOKENS", "EAMP_TRIGGER_MAX_NEW_TOKENS", "keyframes"):
        assert not is_secret_name(name), name


def test_a_log_level_logging_does_not_know_is_refused_when_the_settings_load(monkeypatch) -> None:
    from services.world.settings import WorldSettings

    monkeypatch.setenv("EAMP_LOG_LEVEL", "debug")  # the stack's, in any case
    assert build_settings(WorldSettings).log_level == "DEBUG"
    monkeypatch.setenv("EAMP_LOG_LEVEL", "verbose")
    with pytest.raises(SettingsError, match=r"EAMP_WORLD_LOG_LEVEL or EAMP_LOG_LEVEL.*'verbose'"):
        build_settings(WorldSettings)
    assert build_settings(WorldSettings, log_level="warn").log_level == "WARNING"  # option wins
    monkeypatch.delenv("EAMP_LOG_LEVEL")
    with pytest.raises(SettingsError, match=r"no log level; one of DEBUG, INFO, WARNING"):
        build_settings(WorldSettings, log_level="loud")  # --log-level loud
