"""Project-wide fixtures: a real Zenoh router on loopback and buses joined to it."""

from __future__ import annotations

import functools
import itertools
import os
import random
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ["EAMP_ZENOH__MULTICAST"] = "false"

pytest_plugins = ["tests.support.fixtures"]

from eamp.launch import stack_env  # noqa: E402
from shared.bus import Bus  # noqa: E402
from shared.settings import ZenohSettings  # noqa: E402


@functools.cache
def _own_ports() -> Iterator[int] | None:
    """Ports only this pytest process hands out, in turn from a random one: outside the range
    the kernel draws from for a bind to port 0 and for every outgoing connection, and under
    pytest-xdist a share of its own per worker. A port a subprocess binds seconds after
    free_port() returned it (a router, a service) is then not taken meanwhile by another
    worker's port-0 bind, as a port from the kernel's range could be. None where the range
    cannot be read (not Linux): free_port() asks the kernel then."""
    try:
        text = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text()
        low, high = map(int, text.split())
    except (OSError, ValueError):
        return None
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw")
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    ports = [*range(10000, low), *range(high + 1, 65536)][int(worker) :: workers]
    if not ports:
        return None
    start = random.Random().randrange(len(ports))  # (its own: a test seeding random is not)
    return itertools.cycle(ports[start:] + ports[:start])


def free_port() -> int:
    """A loopback TCP port that nothing listens on now (see _own_ports)."""
    ports = _own_ports()
    if ports is None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    for port in itertools.islice(ports, 65536):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))  # (no SO_REUSEADDR: a port in TIME_WAIT is busy)
            except OSError:
                continue
            return port
    raise RuntimeError("no free loopback port outside the kernel's ephemeral range")


@pytest.fixture(scope="session")
def router_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A router for the whole test session on a free loopback port, in a process of its own
    as ``eamp run``'s and docker-compose's are: in this process its threads would share
    zenoh's runtime with the test's sessions, whose Python callbacks wait for the GIL."""
    from eamp.experiments.stack import Router

    with Router(tmp_path_factory.mktemp("router")) as router:
        yield router.endpoint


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
