"""Run one episode from a test on a started stack (the test process is the runner)."""

from __future__ import annotations

from typing import Any

from eamp.experiments.episode import EpisodeResult, run_episode
from eamp.experiments.stack import Stack
from eamp.experiments.trace import Trace
from shared.bus import Bus
from shared.settings import ZenohSettings


async def episode(stack: Stack, scenario: str, seed: int, **kw: Any) -> tuple[EpisodeResult, Trace]:
    zs = ZenohSettings(mode="client", connect=[stack.endpoint], namespace=stack.namespace)
    async with Bus(zs, service="test-runner") as bus:
        return await run_episode(stack, bus, scenario, seed, **kw)
