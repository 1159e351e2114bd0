"""A second process for bus tests: echoes every message type back on ``echo/<type>``.

Run as ``python -m tests.shared.echo_peer``; joins the bus from EAMP_ZENOH__* variables.
"""

from __future__ import annotations

import asyncio

from shared import messages as m
from shared.runtime import run_service
from shared.settings import BusSettings


async def main(bus, stop: asyncio.Event) -> None:
    async def pump(model: type[m.Message]) -> None:
        sub = bus.subscribe(f"{bus.keys.ns}/in/{model.__name__}", model)
        async for msg in sub:
            bus.publish(f"{bus.keys.ns}/echo/{model.__name__}", msg)

    tasks = [asyncio.create_task(pump(t)) for t in m.MESSAGE_TYPES]
    await stop.wait()
    for t in tasks:
        t.cancel()


if __name__ == "__main__":
    s = BusSettings()
    raise SystemExit(run_service("echo", s.zenoh, main, "WARNING"))
