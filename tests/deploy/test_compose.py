"""docker-compose.yml cannot be brought up here (no Docker engine), so check what it says:
every service's command and environment pass the service's own ``--check``, every
environment key is a setting that service knows, ports are published on loopback and agree
with the CLI, secrets come from the shell, and the torch images take CPU wheels."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.controller.settings import ControllerSettings
from services.strategy.config import StrategySettings as StrategySettings
from services.trigger.settings import TriggerSettings
from services.world.settings import WorldSettings
from shared.settings import ZenohSettings, is_secret_name, recordable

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


def image_env(dockerfile: Path) -> dict[str, str]:
    """The ENV the image sets (``ENV K=V K=V`` with continued lines)."""
    text = dockerfile.read_text().replace("\\\n", " ")
    env: dict[str, str] = {}
    for line in re.findall(r"^ENV\s+(.*)$", text, re.M):
        env.update(dict(pair.split("=", 1) for pair in shlex.split(line)))
    return env


def published(ports: list[str]) -> dict[int, str]:
    """Container port -> the host address it is published on (compose "IP:HOST:CONTAINER")."""
    out = {}
    for spec in ports:
        parts = spec.split(":")
        assert len(parts) == 3, f"{spec!r}: give the host address (127.0.0.1:...)"
        out[int(parts[2])] = parts[0]
    return out


def test_every_service_has_a_container_and_the_router_is_there() -> None:
    assert set(SETTINGS) | {"zenoh"} == set(COMPOSE["services"])
    router = COMPOSE["services"]["zenoh"]
    assert router["image"].startswith("eclipse/zenoh")
    cmd = router["command"]
    assert "--no-multicast-scouting" in cmd  # nothing goes to 224.0.0.224
    assert cmd[cmd.index("--listen") + 1] == "tcp/0.0.0.0:7447"  # where the services connect
    assert published(router["ports"]) == {7447: "127.0.0.1"}  # the bus has no authentication
    for name in SETTINGS:  # the router may come up after a service: it waits, not exits
        svc = COMPOSE["services"][name]
        assert float(svc["environment"]["EAMP_ZENOH__JOIN_TIMEOUT_S"]) >= 30
        # --exit-code-from ends the stack at a container's first exit: a restart never comes
        assert "restart" not in svc


def compose_run(name: str, extra: list[str]) -> subprocess.CompletedProcess[str]:
    """The service's container command run here, with the image's and compose's environment
    (a value compose substitutes from the shell, ``${X:-}``, is empty, as with X unset)."""
    svc = COMPOSE["services"][name]
    dockerfile = ROOT / svc["build"]["dockerfile"]
    cmd = entrypoint(dockerfile)
    assert cmd[:3] == ["python", "-m", f"services.{name}"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("EAMP_")}
    env.update(image_env(dockerfile))
    env.update({k: "" if v.startswith("${") else v for k, v in svc["environment"].items()})
    return subprocess.run(
        [sys.executable, *cmd[1:], *svc.get("command", []), *extra],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=180,
    )


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_command_and_environment_pass_the_services_own_check(name: str) -> None:
    # --check builds the settings from the command and the environment, and loads what the
    # service loads before it joins the bus (scenario, models, solver): a bad value fails it
    out = compose_run(name, ["--check"])
    assert out.returncode == 0, out.stderr[-2000:]
    settings = json.loads(out.stdout.strip().splitlines()[-1])["settings"]
    assert settings["zenoh"]["connect"] == ["tcp/zenoh:7447"]
    assert settings["zenoh"]["mode"] == "client" and not settings["zenoh"]["multicast"]
    cmd = COMPOSE["services"][name]["command"]
    if "--mode" in cmd:
        assert settings["mode"] == cmd[cmd.index("--mode") + 1]
    if name == "strategy":
        assert settings["host"] == "0.0.0.0" and settings["port"] == 8000


def test_check_refuses_what_help_would_let_through() -> None:
    out = compose_run("world", ["--mode", "realtme", "--check"])
    assert out.returncode == 2 and "realtme" in out.stderr, out.stderr[-2000:]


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


def test_strategy_port_matches_the_published_port() -> None:
    svc = COMPOSE["services"]["strategy"]
    cmd = svc["command"]
    port = int(cmd[cmd.index("--port") + 1])
    assert published(svc["ports"]) == {port: "127.0.0.1"}
    assert StrategySettings.model_fields["port"].default == port
    dockerfile = (ROOT / "services" / "strategy" / "Dockerfile").read_text()
    assert re.search(rf"^EXPOSE\s+{port}\s*$", dockerfile, re.M)
    # the image listens on every interface of its container, or -p would reach nothing
    assert (
        image_env(ROOT / "services" / "strategy" / "Dockerfile")["EAMP_STRATEGY_HOST"] == "0.0.0.0"
    )


def test_secrets_only_come_from_the_shell() -> None:
    """Every secret the stack takes is passed from the shell, and no value written in the
    file holds one (a JSON block with an ``api_key`` in it, a URL with credentials)."""
    secrets = set()
    for name in SETTINGS:
        for key, value in COMPOSE["services"][name]["environment"].items():
            if is_secret_name(key):
                secrets.add(key)
                assert value == f"${{{key}:-}}", f"{key}: a secret is never written in the file"
            else:
                assert recordable(value) == value, f"{key} holds a secret"
    assert secrets == {
        "EAMP_API_TOKEN",
        "EAMP_STRATEGY_TEACHER__API_KEY",
        "EAMP_TRIGGER_OPENAI_API_KEY",
    }


@pytest.mark.parametrize("name", ["trigger", "strategy"])
def test_torch_images_take_cpu_wheels(name: str) -> None:
    """PyPI's torch pulls CUDA packages (GBs): the images install from the CPU index unless
    told otherwise, and compose passes the same default."""
    dockerfile = (ROOT / "services" / name / "Dockerfile").read_text()
    m = re.search(r"^ARG TORCH_INDEX_URL=(\S+)$", dockerfile, re.M)
    assert m and m.group(1) == "https://download.pytorch.org/whl/cpu"
    assert '--extra-index-url "$TORCH_INDEX_URL"' in dockerfile
    args = COMPOSE["services"][name]["build"]["args"]
    assert args["TORCH_INDEX_URL"] == "${TORCH_INDEX_URL-" + m.group(1) + "}"


def test_make_setup_takes_the_same_cpu_index_when_given() -> None:
    """Outside docker the index is opt-in (a pip configured with its own torch, as here and in
    CI, must not wait on an index it cannot reach): given, it reaches pip; not given, nothing."""
    url = "https://download.pytorch.org/whl/cpu"

    def setup_lines(*args: str) -> str:
        p = subprocess.run(
            ["make", "-n", "-W", "pyproject.toml", "setup", *args],
            cwd=ROOT,
            env={k: v for k, v in os.environ.items() if k != "TORCH_INDEX_URL"},
            capture_output=True,
            text=True,
            check=True,
        )
        return next(ln for ln in p.stdout.splitlines() if "pip install" in ln and "-e" in ln)

    assert f"--extra-index-url {url} -e '.[dev]'" in setup_lines(f"TORCH_INDEX_URL={url}")
    assert "--extra-index-url" not in setup_lines()


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_what_the_images_copy_is_in_the_repository(name: str) -> None:
    text = (ROOT / "services" / name / "Dockerfile").read_text()
    sources = [p for line in re.findall(r"^COPY\s+(.*)$", text, re.M) for p in line.split()[:-1]]
    assert sources
    for src in sources:
        assert (ROOT / src).exists(), f"{name}: COPY {src}: no such file"


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_images_run_unprivileged_and_write_nothing_world_writable(name: str) -> None:
    text = (ROOT / "services" / name / "Dockerfile").read_text()
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0"), f"{name}: runs as root"
    world_writable = r"chmod\s+(-R\s+)?([ao]\+[rwxXst]*w|[0-7]*[2367](\s|$))"
    assert not re.search(world_writable, text, re.M), f"{name}: makes files world-writable"
