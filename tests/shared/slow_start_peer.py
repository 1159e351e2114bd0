"""A service whose subscriptions come late (as after a model load); echoes ``in`` to ``out``."""

from __future__ import annotations

import asyncio

from shared import messages as m
from shared.runtime import run_service
from shared.settings import BusSettings


async def main(bus, stop: asyncio.Event) -> None:
    await asyncio.sleep(1.0)  # e.g. loading weights
    sub = bus.subscribe(f"{bus.keys.ns}/in", m.EgoState)
    async for msg in sub:
        bus.publish(f"{bus.keys.ns}/out", msg)


if __name__ == "__main__":
    raise SystemExit(run_service("slow", BusSettings().zenoh, main, "WARNING"))
