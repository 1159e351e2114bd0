"""Temporal-consistency filter of PC-SET (paper eq. 7) with a zero-order hold (eq. 8).

tau*_c = 1 when at least ``m`` of the last ``K`` raw bits are 1. Between evaluations the
filtered bit is held, so a consumer sampling at the 20 Hz control rate sees a step signal.
Pure: no I/O, no clock.
"""

from __future__ import annotations

from collections import deque


class TemporalFilter:
    """m-of-K vote over the most recent raw bits, held between evaluations."""

    def __init__(self, k: int = 3, m: int = 2) -> None:
        if k < 1:
            raise ValueError(f"K must be >= 1, got {k}")
        if not 1 <= m <= k:
            raise ValueError(f"m must satisfy 1 <= m <= K (K={k}), got {m}")
        self.k = k
        self.m = m
        self._bits: deque[bool] = deque(maxlen=k)
        self._held = False

    def update(self, raw: bool) -> bool:
        """Push one raw bit (one evaluation) and return the new filtered bit."""
        self._bits.append(bool(raw))
        self._held = sum(self._bits) >= self.m
        return self._held

    @property
    def value(self) -> bool:
        """The held filtered bit (zero-order hold between evaluations)."""
        return self._held

    def window(self) -> tuple[bool, ...]:
        return tuple(self._bits)

    def reset(self) -> None:
        self._bits.clear()
        self._held = False
