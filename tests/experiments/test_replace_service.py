"""docs/replace-a-service.md: the outside controller of the docs drives the real world."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from eamp.experiments.stack import spawn
from eamp.launch import stop_all
from shared.bus import Bus
from shared.messages import ControlCommand, EpisodeStatus
from tests.support.waiting import until

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "replace-a-service.md"
EXAMPLE = ROOT / "eamp" / "experiments" / "example_controller.py"


def test_the_doc_shows_the_tested_example_verbatim() -> None:
    doc = DOC.read_text()
    start = doc.index("```python\n", doc.index("<!-- example:")) + len("```python\n")
    block = doc[start : doc.index("```\n", start)]
    assert block == EXAMPLE.read_text()


@pytest.mark.timeout(180)
async def test_an_outside_controller_replaces_the_controller_service(
    zenoh_env: dict[str, str], bus: Bus, tmp_path: Path
) -> None:
    status = bus.subscribe(bus.keys.episode, EpisodeStatus, "queue")
    cmds = bus.subscribe(bus.keys.command, ControlCommand, "queue", 1 << 16)
    env = {**zenoh_env, "EAMP_WORLD_WAIT_FOR": "controller"}
    procs = {
        "mine": spawn([sys.executable, str(EXAMPLE)], env, tmp_path / "mine.log"),
        "world": spawn(
            [
                sys.executable,
                "-m",
                "services.world",
                "--scenario",
                "logistics-easy",
                "--seed",
                "4",
                "--time-limit-s",
                "6",
            ],
            env,
            tmp_path / "world.log",
        ),
    }
    try:
        final = None
        while final is None:
            s = await status.get(timeout_s=150)
            final = s if s.state != "running" else None
    finally:
        stop_all(procs)
    m = final.metrics
    assert final.state == "timeout" and not m.collision  # 6 s of driving, no crash
    assert m.watchdog_stops == 0  # a command arrived for every tick
    assert m.tlen_m > 10.0  # it follows the route forward
    # one command per tick (the last ones may still be in flight to this listener)
    await until(lambda: cmds.received >= final.tick, "a command per tick received")
    assert cmds.received == final.tick
    assert "road departures=0" in final.reason
