"""msgpack codec for bus messages, with validation on decode and counted drops."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import TypeVar

import msgpack
from pydantic import ValidationError

from shared.messages import Message

M = TypeVar("M", bound=Message)
log = logging.getLogger("eamp.codec")


class DecodeError(ValueError):
    """A payload that is not valid msgpack of the expected message."""


def encode(msg: Message) -> bytes:
    """Serialise a message; bytes fields stay binary (msgpack bin), never base64."""
    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


def payload_tick(data: bytes) -> int | None:
    """The ``tick`` of a payload that did not decode, where it can still be read (a map with
    a non-negative integer ``tick``), so a lockstep reader knows which tick went without it;
    None otherwise."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:  # (any of msgpack's errors: it is not msgpack)
        return None
    tick = obj.get("tick") if isinstance(obj, dict) else None
    return tick if type(tick) is int and tick >= 0 else None


def decode(data: bytes, model: type[M]) -> M:
    """Parse and validate ``data`` as ``model``; raise DecodeError with the reason."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(f"not msgpack: {str(exc) or type(exc).__name__}") from exc
    if not isinstance(obj, dict):
        raise DecodeError(f"expected a map, got {type(obj).__name__}")
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise DecodeError(f"invalid {model.SCHEMA}: {exc.errors(include_url=False)}") from exc


class DropCounter:
    """Counts dropped payloads per topic and logs at most once per second per topic."""

    def __init__(
        self, log_interval_s: float = 1.0, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.counts: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}
        self._interval = log_interval_s
        self._clock = clock
        # drops are counted on Zenoh's threads, totals read on the event loop (/metrics)
        self._lock = threading.Lock()

    def drop(self, topic: str, reason: str) -> None:
        with self._lock:
            self.counts[topic] += 1
        now = self._clock()
        if now - self._last_log.get(topic, -1e9) >= self._interval:
            self._last_log[topic] = now
            log.warning(
                "dropped payload on %s (%d so far): %s", topic, self.counts[topic], reason[:300]
            )

    def watch(self, topic: str) -> None:
        """Count ``topic`` from 0, so that a reader of :meth:`by_topic` sees it before any drop."""
        with self._lock:
            self.counts.setdefault(topic, 0)

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def by_topic(self, dropped_only: bool = False) -> dict[str, int]:
        """Per topic, the payloads dropped so far (``dropped_only``: those with any)."""
        with self._lock:
            return {t: n for t, n in sorted(self.counts.items()) if n or not dropped_only}
