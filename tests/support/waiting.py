"""Waiting for a condition instead of sleeping for a guessed time: a loaded 2-core CI machine
can take far longer than a quiet one, and a test must not depend on how fast it is."""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import Callable

from shared.bus import Bus

#: the bound on any wait: only a broken test or service takes this long
WAIT_S = 10.0


async def until(pred: Callable[[], object], what: str, timeout_s: float = WAIT_S) -> None:
    """Return once ``pred()`` is true; fail naming ``what`` after ``timeout_s``."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not pred():
        if loop.time() > end:
            raise AssertionError(f"not within {timeout_s:g} s: {what}")
        await asyncio.sleep(0.02)


async def announced(node_bus: Bus, observer: Bus, name: str) -> None:
    """Declare ``name``'s liveliness token on ``node_bus`` and return once ``observer`` sees it.

    Zenoh keeps a session's declarations in order on its link, and the router forwards them
    in order: a token declared after a node's subscriptions and queryables is seen only after
    them, so once it is seen, what ``observer`` publishes or asks reaches the node (the same
    rule the services' own tokens follow in ``shared.runtime.serve``). The token's name gets
    a unique suffix: a same-named token of a session just closed may not have gone yet.
    """
    token = f"{name}-{uuid.uuid4().hex[:8]}"
    watch = observer.watch_alive()
    try:
        node_bus.declare_alive(token)
        await until(lambda: token in watch.alive, f"{name}'s token seen")
    finally:
        observer.unwatch(watch)
