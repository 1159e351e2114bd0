"""Latency profiles: what ``latency_ms`` a trigger event carries.

``measured`` reports the real wall time of the computation (realtime experiments);
``paper`` fixes it at the paper's 333 ms; a number (``"250"``) fixes it at that many ms.
Fixed profiles make lockstep results independent of machine speed, because events take
effect at ``sim_time_s + latency_ms / 1000``.
"""

from __future__ import annotations

from dataclasses import dataclass

PAPER_TRIGGER_MS = 333.0
PROFILES = ("measured", "paper")


@dataclass(frozen=True)
class LatencyProfile:
    name: str
    fixed_ms: float | None

    @classmethod
    def parse(cls, spec: str) -> LatencyProfile:
        """``measured``, ``paper`` or a non-negative number of milliseconds."""
        s = spec.strip().lower()
        if s == "measured":
            return cls("measured", None)
        if s == "paper":
            return cls("paper", PAPER_TRIGGER_MS)
        try:
            ms = float(s.removesuffix("ms"))
        except ValueError:
            raise ValueError(
                f"unknown latency profile {spec!r}: use one of {PROFILES} or a number of ms"
            ) from None
        if not (0 <= ms < float("inf")):  # (NaN fails too)
            raise ValueError(f"latency must be a finite number of ms >= 0, got {ms}")
        return cls(f"fixed-{ms:g}ms", ms)

    def latency_ms(self, measured_ms: float) -> float:
        return max(0.0, measured_ms) if self.fixed_ms is None else self.fixed_ms

    def effective_time_s(self, sim_time_s: float, measured_ms: float) -> float:
        """When an event computed from data at ``sim_time_s`` takes effect."""
        return sim_time_s + self.latency_ms(measured_ms) / 1000.0
