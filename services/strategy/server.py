"""Run the FastAPI app on uvicorn inside an existing event loop (beside the Zenoh node)."""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator
from typing import Any


def make_server(app: Any, host: str, port: int, log_level: str = "warning") -> Any:
    """A uvicorn server that leaves signal handling to its caller (shared.runtime)."""
    import uvicorn

    class _Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            yield

    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level.lower(),
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=2,
        log_config=None,
    )
    return _Server(config)


BACKLOG = 2048  # uvicorn's default


def only_local(host: str) -> bool:
    """Whether a listening address is reachable from this machine only (loopback)."""
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def socket_url(sock: socket.socket) -> str:
    """The base URL a bound socket serves (port 0 was a free one: this names it)."""
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket (port 0: a free one; read it from getsockname()).

    It listens at once, not when uvicorn starts after the backends have loaded: with
    SO_REUSEADDR two sockets that only bound may share a port, so a second service started
    in that window would pass the check and fail later with a traceback. Connections made
    while the backends load wait in the backlog."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET  # "::1", "::" as uvicorn takes
    # IPPROTO_TCP explicitly: asyncio only sets TCP_NODELAY on accepted sockets whose proto is
    # TCP, and without it Nagle + delayed ACK add ~40 ms to every response.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(BACKLOG)
    except OSError:
        sock.close()
        raise
    return sock
