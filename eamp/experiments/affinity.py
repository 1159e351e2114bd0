"""Which CPU each bench worker (and the stack it starts) runs on.

A lockstep stack is a pipeline: the world, the trigger, the strategy service and the
controller take turns, so one stack seldom needs two CPUs at once. With as many workers as
CPUs, keeping each stack on its own CPU saves the cross-CPU wake-ups and cache refills of
every hand-off: about 10 % less wall time per tick on a 2-core machine (docs/experiments.md).
Where a process runs never changes a lockstep result.
"""

from __future__ import annotations

import os
from collections.abc import Sequence


def available_cpus() -> list[int]:
    """The CPUs this process may run on (empty where the OS cannot say or pin)."""
    if not hasattr(os, "sched_getaffinity"):
        return []
    return sorted(os.sched_getaffinity(0))


def plan_cpus(workers: int, cpus: Sequence[int], pin: bool | None = None) -> list[int] | None:
    """The CPU of each worker, or None to leave placement to the OS.

    ``pin=None`` (auto) pins only when there are exactly as many workers as CPUs, at least
    two: with fewer workers a stack may use the spare CPUs, with more the CPUs would be
    shared unevenly. ``pin=True`` pins round robin whatever the counts; ``False`` never pins.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if pin is False or (pin is None and (workers < 2 or workers != len(cpus))):
        return None
    if not cpus:
        raise ValueError("cannot pin workers to CPUs here: the OS has no sched_setaffinity")
    return [cpus[i % len(cpus)] for i in range(workers)]


def pin_process(cpu: int) -> list[int]:
    """Keep this process, and every process it starts from now on, on ``cpu``; returns the
    CPUs it may run on afterwards (read back, not assumed)."""
    os.sched_setaffinity(0, {cpu})
    return available_cpus()


def pin_or_run_free(cpu: int | None) -> tuple[list[int], str | None]:
    """Pin to ``cpu`` if given and possible; else run where the OS allows. Returns the CPUs
    read back and, where a pin failed (say a CPU outside the container's cpuset), why: a
    placement never changes a lockstep result, so it is not worth stopping a bench for."""
    if cpu is None:
        return available_cpus(), None
    try:
        return pin_process(cpu), None
    except OSError as exc:
        return available_cpus(), f"not pinned to CPU {cpu} ({exc}); running unpinned"
