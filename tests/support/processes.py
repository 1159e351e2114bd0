"""An `eamp` command in a process group of its own, as a terminal runs it."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def eamp_in_own_group(*args: str) -> Iterator[subprocess.Popen[str]]:
    """``python -m eamp ARGS`` as the leader of a new process group: ``os.killpg`` then
    signals all of it, as a terminal's Ctrl-C does. Stderr is piped. If the command is still
    running when the test leaves (a failed assertion), its group is killed; once it has ended
    nothing is, so that a test can still see what outlived it."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "EAMP_ZENOH__MULTICAST": "false"}
    p = subprocess.Popen(
        [sys.executable, "-m", "eamp", *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        yield p
    finally:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        if p.stderr is not None:
            p.stderr.close()
