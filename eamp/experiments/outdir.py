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
# (and what one that stopped early left: its trace so far, a file cut off mid-write)
RUN_FILES = (
    "metrics.json",
    "trace.jsonl",
    "bev.png",
    "speed.png",
    "trace.partial.jsonl",
    "metrics.json.tmp",
    "trace.jsonl.tmp",
    "trace.partial.jsonl.tmp",
)


class OutDirBusyError(ValueError):
    """Another eamp command is writing into this ``--out``."""


@contextmanager
def claimed(out: Path) -> Iterator[bool]:
    """Hold ``out`` for this process (an advisory lock, released when it ends, however it
    ends): two runs into one folder would interleave their logs and keep one's metrics.
    Yields whether an eamp command had used the folder before (its lock file was there)."""
    out.mkdir(parents=True, exist_ok=True)
    used_before = (out / LOCK_NAME).exists()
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
        yield used_before
    finally:
        os.close(fd)


def clear_earlier_run(out: Path, running: Path | None = None, used_before: bool = False) -> bool:
    """Remove what an earlier ``eamp run`` wrote into ``out`` (its metrics, trace, plots,
    logs and scenario copy), so that a run that writes fewer files (``--no-plots``) or stops
    early leaves none of the old ones beside its own. True when there was one.

    Only a folder that an eamp command wrote is cleared (its ``metrics.json`` is an episode
    record, or ``used_before``: :func:`claimed` found its lock file); a scenario copy that is
    the file about to be run (``running``: re-running a piped scenario from its kept copy)
    stays."""
    record = _episode_record(out / "metrics.json")
    if record is None and not used_before:
        return False
    paths = [out / name for name in RUN_FILES] + sorted((out / "logs").glob("*.log"))
    copy = (record or {}).get("provenance", {}).get("scenario_copy")
    kept = Path(copy).resolve() if isinstance(copy, str) else None
    in_out = kept is not None and kept.parent == out.resolve()
    if in_out and (running is None or kept != running.resolve()):
        paths.append(Path(copy))
    found = False
    for p in paths:
        if p.is_file():
            p.unlink()
            found = True
    return found


def _episode_record(path: Path) -> dict | None:
    """``path`` as an ``eamp run`` metrics file, or None (absent, or someone else's)."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    prov = record.get("provenance") if isinstance(record, dict) else None
    return record if isinstance(prov, dict) and "metrics_version" in prov else None
