"""The router of a run or bench binds a port found free a moment before; if something took it
in between, the router exits and another port is tried instead of failing the run."""

from __future__ import annotations

import socket
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from eamp.experiments import stack
from eamp.launch import listening
from tests.conftest import free_port

# a listener is told from the router's own through Linux's /proc (eamp.launch.listens_on);
# elsewhere any listener on the port is taken for the router, as before, and nothing retried
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


@pytest.fixture
def busy() -> Iterator[int]:
    """A loopback port something else listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", free_port()))
        s.listen()
        yield s.getsockname()[1]


def test_a_router_whose_port_was_taken_meanwhile_listens_on_another(
    busy: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ports = iter([busy, free_port()])
    monkeypatch.setattr(stack, "free_port", lambda: next(ports))
    with stack.Router(tmp_path) as router:
        assert router.proc.poll() is None
        assert router.endpoint != f"tcp/127.0.0.1:{busy}"
        assert listening(("127.0.0.1", int(router.endpoint.rsplit(":", 1)[1])))
    assert str(busy) in (tmp_path / "router.log").read_text()  # the first try, kept in its log


def test_a_router_that_finds_every_port_taken_says_so_with_its_log(
    busy: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(stack, "free_port", lambda: busy)
    with pytest.raises(stack.StackError, match=r"router exited with code .*router\.log"):
        stack.Router(tmp_path)
    assert (tmp_path / "router.log").read_text().count(str(busy)) >= stack.Router.ATTEMPTS
