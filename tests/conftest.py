"""Project-wide fixtures: a real Zenoh router on loopback and buses joined to it."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ["EAMP_ZENOH__MULTICAST"] = "false"

pytest_plugins = ["tests.support.fixtures"]

from eamp.launch import stack_env  # noqa: E402
from shared.bus import Bus  # noqa: E402
from shared.router import open_router  # noqa: E402
from shared.settings import ZenohSettings  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def router_endpoint() -> str:
    """A router for the whole test session, listening on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router([endpoint])
    yield endpoint
    session.close()


@pytest.fixture
def zenoh_settings(router_endpoint: str) -> ZenohSettings:
    """Client settings on the test router, in a fresh namespace so tests never cross."""
    return ZenohSettings(
        mode="client",
        connect=[router_endpoint],
        namespace=f"eamp/test-{uuid.uuid4().hex[:8]}",
    )


@pytest.fixture
def zenoh_env(zenoh_settings: ZenohSettings) -> dict[str, str]:
    """Environment for a subprocess that must join the same bus and namespace."""
    return stack_env(zenoh_settings.connect[0], zenoh_settings.namespace)


@pytest.fixture
async def bus(zenoh_settings: ZenohSettings):
    async with Bus(zenoh_settings, service="test") as b:
        yield b
