"""Echo peer for ``eamp bench bus``: a second process that answers pings.

``--raw`` echoes with bare zenoh-python callbacks (the baseline); otherwise it echoes through
the project's bus (decode, validate, re-encode), as a real service would.
"""

from __future__ import annotations

import asyncio
import sys

from shared import messages as m
from shared.bus import Bus
from shared.settings import BusSettings


async def project_echo(prefix: str) -> None:
    settings = BusSettings().zenoh
    async with Bus(settings, service="bench-echo") as bus:
        bus.declare_alive()
        small = bus.subscribe(f"{prefix}/ping/small", m.EgoState, policy="queue")
        frame = bus.subscribe(f"{prefix}/ping/frame", m.CameraFrame, policy="queue")

        async def pump(sub, key: str) -> None:
            async for msg in sub:
                bus.publish(key, msg)

        await asyncio.gather(
            pump(small, f"{prefix}/pong/small"),
            pump(frame, f"{prefix}/pong/frame"),
            asyncio.to_thread(sys.stdin.read),  # exit when the parent closes stdin
            return_exceptions=True,
        )


def raw_echo(prefix: str) -> None:
    import zenoh

    session = zenoh.open(BusSettings().zenoh.to_config())
    pub = session.declare_publisher(f"{prefix}/pong/raw")
    sub = session.declare_subscriber(f"{prefix}/ping/raw", lambda s: pub.put(s.payload))
    token = session.liveliness().declare_token(f"{prefix}/alive/bench-raw")
    sys.stdin.read()
    token.undeclare()
    sub.undeclare()
    session.close()


if __name__ == "__main__":
    prefix = sys.argv[1]
    if "--raw" in sys.argv:
        raw_echo(prefix)
    else:
        asyncio.run(project_echo(prefix))
