"""A service that is slow to get ready (as after a model load); echoes ``in`` to ``out``.

Default: its subscriptions come late. ``--hold``: it subscribes at once but holds its
liveliness token until its "model" has loaded; the echo's ``speed_mps`` says whether it had.
"""

from __future__ import annotations

import asyncio
import sys

from shared import messages as m
from shared.runtime import run_service
from shared.settings import BusSettings


async def late_subscriber(bus, stop: asyncio.Event) -> None:
    await asyncio.sleep(1.0)  # e.g. loading weights
    sub = bus.subscribe(f"{bus.keys.ns}/in", m.EgoState)
    async for msg in sub:
        bus.publish(f"{bus.keys.ns}/out", msg)


async def held_token(bus, stop: asyncio.Event) -> None:
    loaded = bus.hold_alive()
    sub = bus.subscribe(f"{bus.keys.ns}/in", m.EgoState)

    async def load() -> None:
        await asyncio.sleep(1.0)  # e.g. loading weights
        loaded.set()

    task = asyncio.create_task(load())
    async for msg in sub:
        bus.publish(f"{bus.keys.ns}/out", msg.model_copy(update={"speed_mps": float(task.done())}))


if __name__ == "__main__":
    main = held_token if "--hold" in sys.argv else late_subscriber
    raise SystemExit(run_service("slow", BusSettings().zenoh, main, "WARNING"))
