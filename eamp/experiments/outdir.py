"""The ``--out`` folder of ``eamp run`` and the experiments: one writer at a time, and no
file of an earlier run left beside a new one's."""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOCK_NAME = ".eamp.lock"
# what an `eamp run` writes into its folder (the logs are logs/*.log)
RUN_FILES = ("metrics.json", "trace.jsonl", "bev.png", "speed.png")


class OutDirBusyError(ValueError):
    """Another eamp command is writing into this ``--out``."""


@contextmanager
def claimed(out: Path) -> Iterator[None]:
    """Hold ``out`` for this process (an advisory lock, released when it ends, however it
    ends): two runs into one folder would interleave their logs and keep one's metrics."""
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise OutDirBusyError(
                f"--out {out}: another eamp command (pid {holder}) is writing there; "
                "wait for it to end or give another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def clear_earlier_run(out: Path) -> bool:
    """Remove what an earlier ``eamp run`` wrote into ``out`` (its metrics, trace, plots,
    logs and scenario copy), so that a run that writes fewer files (``--no-plots``) or stops
    early leaves none of the old ones beside its own. True when there was one."""
    found = False
    copy = None
    with_metrics = out / "metrics.json"
    if with_metrics.is_file():
        try:
            copy = json.loads(with_metrics.read_text())["provenance"]["scenario_copy"]
        except (ValueError, KeyError, TypeError):
            copy = None
    paths = [out / name for name in RUN_FILES] + sorted((out / "logs").glob("*.log"))
    if copy and Path(copy).resolve().parent == out.resolve():
        paths.append(Path(copy))
    for p in paths:
        if p.is_file():
            p.unlink()
            found = True
    return found
