"""When to evaluate: at most ``rate_hz`` evaluations per second of *sim* time.

The schedule is driven by the sim time of the input, never the wall clock, so a lockstep
run evaluates on the same ticks on any machine. An evaluation is due when at least
``1 / rate_hz`` seconds have passed since the previous one (up to 1 us of float rounding), so a
20 Hz world and a 3 Hz rate evaluate every 7th tick: 2.86 Hz, never faster than asked.
"""

from __future__ import annotations


class EvalSchedule:
    """Decides which ticks are evaluation ticks; pure and resettable per episode."""

    def __init__(self, rate_hz: float = 3.0, dt_s: float = 0.05) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self.dt_s = dt_s
        self._last_s: float | None = None

    def due(self, sim_time_s: float) -> bool:
        """True (and remembered) when an evaluation is due at ``sim_time_s``."""
        if self._last_s is not None and sim_time_s - self._last_s < self.period_s - 1e-6:
            return False
        self._last_s = sim_time_s
        return True

    def reset(self) -> None:
        self._last_s = None
