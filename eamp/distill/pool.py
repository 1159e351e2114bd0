"""The worker pool of the dataset commands (build, outcomes, reverify)."""

from __future__ import annotations

import signal
from collections.abc import Callable
from typing import Any


def fork_pool(workers: int, initializer: Callable[..., None], initargs: tuple[Any, ...]) -> Any:
    """A fork pool whose workers leave Ctrl-C to the parent.

    A terminal's Ctrl-C reaches the whole process group. The parent stops the pool (SIGTERM,
    which ends a worker: shared.cli restores its default in forked children); a worker's own
    KeyboardInterrupt would only add "Process ForkPoolWorker-N:" lines to the way on that the
    command prints."""
    import multiprocessing as mp

    return mp.get_context("fork").Pool(
        workers, initializer=_worker_start, initargs=(initializer, initargs)
    )


def _worker_start(initializer: Callable[..., None], initargs: tuple[Any, ...]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    initializer(*initargs)
