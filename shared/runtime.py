"""Service runtime: logging, signals, bus session, liveliness, graceful stop.

A service is an ``async def main(bus, stop)`` that returns when ``stop`` is set. The runtime
opens the bus, declares ``{ns}/alive/{service}``, turns SIGINT/SIGTERM into ``stop`` and
closes the session on the way out, so no process hangs at exit.
"""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import sys
import time
from collections.abc import Awaitable, Callable

from shared.bus import Bus, BusUnavailableError
from shared.settings import ZenohSettings

ServiceMain = Callable[[Bus, asyncio.Event], Awaitable[None]]


class JsonLineFormatter(logging.Formatter):
    """One JSON object per log line: easy to grep, easy to parse."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "t": round(time.time(), 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        extra = getattr(record, "fields", None)
        if isinstance(extra, dict):
            out.update(extra)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def setup_logging(level: str = "INFO") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLineFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


def log_event(logger: logging.Logger, msg: str, **fields: object) -> None:
    """Log one structured event line with extra fields."""
    logger.info(msg, extra={"fields": fields})


# a log line's field: the work of one tick or edge raised. In realtime no lockstep ack says
# so, and `eamp run` counts these lines in each service's log instead.
TICK_FAILED = "tick_failed"


def log_tick_failure(logger: logging.Logger, msg: str, *args: object) -> None:
    """Log the exception being handled as a failed tick, marked so a runner can count it."""
    logger.error(msg, *args, exc_info=True, extra={"fields": {TICK_FAILED: True}})


async def _declarations_settled(
    bus: Bus, task: asyncio.Task[None], quiet_s: float = 0.1, max_wait_s: float = 10.0
) -> None:
    """Wait until ``main`` has declared its subscriptions (none new for ``quiet_s``).

    The liveliness token means "I am listening": peers such as the world start sending as
    soon as they see it, so it must not appear before the subscriptions exist.
    """
    loop = asyncio.get_running_loop()
    start = loop.time()
    while not task.done() and loop.time() - start < max_wait_s:
        await asyncio.sleep(0.02)
        last = bus.declared_at
        if last is not None and time.monotonic() - last >= quiet_s:
            return


async def _holds_released(bus: Bus, task: asyncio.Task[None]) -> None:
    """Wait for every ``bus.hold_alive()`` event (or for ``main`` to end)."""
    for hold in bus.alive_holds:
        waiter = asyncio.ensure_future(hold.wait())
        await asyncio.wait({waiter, task}, return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        if task.done():
            return


async def serve(name: str, zenoh: ZenohSettings, main: ServiceMain) -> None:
    """Run ``main`` on an open bus until it returns or a stop signal arrives."""
    log = logging.getLogger(f"eamp.{name}")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):  # not the main thread
            pass
    bus = Bus(zenoh, service=name)
    await bus.open()
    try:
        task = asyncio.create_task(main(bus, stop))
        await _declarations_settled(bus, task)
        await _holds_released(bus, task)
        if task.done() and not task.cancelled() and task.exception() is not None:
            task.result()  # it failed while starting: never announce it
        bus.declare_alive()
        log_event(log, "started", service=name, namespace=zenoh.namespace)
        stopper = asyncio.create_task(stop.wait())
        done, _ = await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if task not in done:
            try:
                await asyncio.wait_for(task, timeout=5.0)
            except TimeoutError:
                task.cancel()
                log.warning("main did not stop within 5 s; cancelled")
        else:
            stopper.cancel()
            task.result()
    finally:
        await bus.close()
        log_event(
            log,
            "stopped",
            service=name,
            dropped=bus.drops.total(),
            dropped_by_topic=bus.drops.by_topic(dropped_only=True),
        )


class ServiceFailedError(RuntimeError):
    """Raised by a service's main: it cannot do its job; ``run_service`` prints the message as
    one ``error:`` line and exits with ``code``, without a traceback."""

    def __init__(self, message: str, code: int = 3) -> None:
        super().__init__(message)
        self.code = code


def run_service(name: str, zenoh: ZenohSettings, main: ServiceMain, log_level: str) -> int:
    """Blocking entry point for ``python -m services.NAME``; returns the exit code."""
    setup_logging(log_level)
    try:
        asyncio.run(serve(name, zenoh, main))
    except BusUnavailableError as exc:
        logging.getLogger(f"eamp.{name}").error(str(exc))
        return 2
    except ServiceFailedError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return exc.code
    except KeyboardInterrupt:
        pass
    return 0
