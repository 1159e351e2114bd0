"""docker-compose.yml cannot be brought up here (no Docker engine), so check what it says:
every service's command is a real entry point with real options, every environment key is a
setting that service knows, and the ports agree with the CLI defaults."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.controller.settings import ControllerSettings
from services.strategy.config import Settings as StrategySettings
from services.trigger.settings import TriggerSettings
from services.world.settings import WorldSettings
from shared.settings import ZenohSettings

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SETTINGS = {
    "world": (WorldSettings, "EAMP_WORLD_"),
    "trigger": (TriggerSettings, "EAMP_TRIGGER_"),
    "strategy": (StrategySettings, "EAMP_STRATEGY_"),
    "controller": (ControllerSettings, "EAMP_CONTROLLER_"),
}


def entrypoint(dockerfile: Path) -> list[str]:
    m = re.search(r"^ENTRYPOINT\s+(\[.*\])\s*$", dockerfile.read_text(), re.M)
    assert m, f"{dockerfile} has no exec-form ENTRYPOINT"
    return json.loads(m.group(1))


def test_every_service_has_a_container_and_the_router_is_there() -> None:
    assert set(SETTINGS) | {"zenoh"} == set(COMPOSE["services"])
    assert COMPOSE["services"]["zenoh"]["image"].startswith("eclipse/zenoh")
    assert "7447:7447" in COMPOSE["services"]["zenoh"]["ports"]


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_command_is_a_real_entry_point(name: str) -> None:
    svc = COMPOSE["services"][name]
    dockerfile = ROOT / svc["build"]["dockerfile"]
    cmd = entrypoint(dockerfile)
    assert cmd[:3] == ["python", "-m", f"services.{name}"]
    # Unknown options make the CLI fail before it reaches --help.
    out = subprocess.run(
        [sys.executable, *cmd[1:], *svc.get("command", []), "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_environment_keys_are_known_settings(name: str) -> None:
    cls, prefix = SETTINGS[name]
    env = COMPOSE["services"][name]["environment"]
    for key in env:
        if key.startswith("EAMP_ZENOH__"):
            assert key.removeprefix("EAMP_ZENOH__").lower() in ZenohSettings.model_fields, key
        elif key == "EAMP_API_TOKEN":
            assert name == "strategy"
        else:
            assert key.startswith(prefix), f"{key} is not an {prefix}* setting"
            field = key.removeprefix(prefix).lower().split("__")[0]
            assert field in cls.model_fields, f"{key}: {cls.__name__} has no field {field!r}"


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_bus_settings_point_at_the_router(name: str, monkeypatch) -> None:
    env = COMPOSE["services"][name]["environment"]
    for k, v in env.items():
        if k.startswith("EAMP_") and not v.startswith("${"):
            monkeypatch.setenv(k, v)
    cls, _ = SETTINGS[name]
    z = cls().zenoh
    assert z.connect == ["tcp/zenoh:7447"] and z.mode == "client" and not z.multicast


def test_strategy_port_matches_the_published_port() -> None:
    svc = COMPOSE["services"]["strategy"]
    cmd = svc["command"]
    port = cmd[cmd.index("--port") + 1]
    assert f"{port}:{port}" in svc["ports"]
    assert StrategySettings.model_fields["port"].default == int(port)


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_images_run_unprivileged_and_write_nothing_world_writable(name: str) -> None:
    text = (ROOT / "services" / name / "Dockerfile").read_text()
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0"), f"{name}: runs as root"
    world_writable = r"chmod\s+(-R\s+)?([ao]\+[rwxXst]*w|[0-7]*[2367](\s|$))"
    assert not re.search(world_writable, text, re.M), f"{name}: makes files world-writable"
