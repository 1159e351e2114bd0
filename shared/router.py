"""A Zenoh router inside a Python process, for machines without ``zenohd``.

Services join as clients (see :class:`shared.settings.ZenohSettings`); docker-compose
uses the ``eclipse/zenoh`` image for the same role.
"""

from __future__ import annotations

import json
import signal
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh


def router_config(listen: list[str]) -> zenoh.Config:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def open_router(listen: list[str]) -> zenoh.Session:
    """Open and return a router session (the caller closes it)."""
    import zenoh

    from shared.bus import BusUnavailableError

    try:
        return zenoh.open(router_config(listen))
    except zenoh.ZError as exc:  # zenoh's own error (a bad endpoint, a port in use): say what
        # was asked for; any other exception is a bug and keeps its traceback
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BusUnavailableError(
            f"cannot open a Zenoh router listening on {', '.join(listen)}: {first} "
            "(an endpoint is like tcp/127.0.0.1:7447; is the port free?)"
        ) from exc


def run_router(listen: list[str]) -> None:
    """Serve until SIGINT/SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_router(listen)
    print(f"zenoh router listening on {', '.join(listen)}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
