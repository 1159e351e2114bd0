"""A realtime run has no lockstep acks: a service's failed ticks are counted from its log."""

from __future__ import annotations

import logging
from pathlib import Path

from eamp.experiments.episode import tick_failures
from shared.runtime import JsonLineFormatter, log_event, log_tick_failure


def _service_log(path: Path, name: str) -> logging.Logger:
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(JsonLineFormatter())
    logger = logging.getLogger(f"test-tick-failures.{name}")
    logger.handlers[:] = [handler]
    logger.propagate = False
    logger.setLevel(logging.INFO)
    return logger


def test_only_lines_marked_as_failed_ticks_are_counted(tmp_path: Path) -> None:
    trigger = _service_log(tmp_path / "trigger.log", "trigger")
    strategy = _service_log(tmp_path / "strategy.log", "strategy")
    _service_log(tmp_path / "controller.log", "controller").info("nothing went wrong")
    for k in range(2):
        try:
            raise KeyError(f"tick {k}")
        except KeyError:
            log_tick_failure(trigger, "tick %d failed; going on", k)
    try:
        raise RuntimeError("teacher unreachable")
    except RuntimeError:  # an error by design (a fallback), not a failed tick
        strategy.exception("backend raised")
    log_event(strategy, "decision", note='"tick_failed" in a message is not the field')
    try:
        raise ValueError("bad edge")
    except ValueError:
        log_tick_failure(strategy, "realtime edge %d failed", 7)
    for logger in (trigger, strategy):
        for h in logger.handlers:
            h.close()
    with (tmp_path / "strategy.log").open("a") as f:
        f.write('Traceback, not JSON: "tick_failed": true\n')
    assert tick_failures(tmp_path) == {"trigger": 2, "strategy": 1}
    assert "KeyError: 'tick 1'" in (tmp_path / "trigger.log").read_text()
