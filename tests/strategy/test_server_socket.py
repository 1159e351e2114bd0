"""The pre-bound HTTP socket must be a TCP one, or asyncio skips TCP_NODELAY on accepted
connections and Nagle + delayed ACK add ~40 ms to every response."""

from __future__ import annotations

import socket

from services.strategy.server import bind_socket


def test_accepted_connections_get_tcp_nodelay() -> None:
    import asyncio

    listener = bind_socket("127.0.0.1", 0)
    assert listener.proto == socket.IPPROTO_TCP
    port = listener.getsockname()[1]
    seen: list[int] = []

    async def main() -> None:
        accepted = asyncio.Event()

        async def on_conn(reader, writer) -> None:
            sock = writer.get_extra_info("socket")
            seen.append(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            accepted.set()
            writer.close()

        server = await asyncio.start_server(on_conn, sock=listener)
        _, w = await asyncio.open_connection("127.0.0.1", port)
        await asyncio.wait_for(accepted.wait(), 10)  # a bound only: it is accepted at once
        w.close()
        server.close()
        await server.wait_closed()

    asyncio.run(main())
    assert seen and seen[0] != 0


def test_a_second_service_on_the_same_port_is_refused_at_once() -> None:
    """The first socket listens when it is bound, so the port is taken before the backends
    load (two sockets that only bound with SO_REUSEADDR would both pass)."""
    import errno

    import pytest

    first = bind_socket("127.0.0.1", 0)
    try:
        with pytest.raises(OSError) as info:
            bind_socket("127.0.0.1", first.getsockname()[1])
        assert info.value.errno == errno.EADDRINUSE
    finally:
        first.close()
