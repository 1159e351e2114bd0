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


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening-ready TCP socket (port 0: a free one; read it from getsockname())."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET  # "::1", "::" as uvicorn takes
    # IPPROTO_TCP explicitly: asyncio only sets TCP_NODELAY on accepted sockets whose proto is
    # TCP, and without it Nagle + delayed ACK add ~40 ms to every response.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    return sock
