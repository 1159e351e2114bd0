"""Writing a file whole or not at all, and the digest that names a file.

A result, trace, manifest or checkpoint is written to ``<name>.tmp`` beside it, flushed to
disk and renamed over the old one (:func:`write_atomic`, :func:`write_json`, or
:func:`replacing` for a library that writes the file itself): a reader, a resumed run or a
crash sees the old file or the new one, never half of one. What a crash mid-write leaves is
that ``<name>.tmp`` (``eamp run`` clears those of its own files: ``RUN_FILES`` in
:mod:`eamp.experiments.outdir`). A file is named by the
first 16 hex digits of its sha256 (:func:`file_digest`). Standard library only: cheap to
import anywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp"  # the temporary file is the target's name with this after it


@contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """The temporary path beside ``path`` for the caller to write (``torch.save``, say);
    when the block ends without an error it is flushed to disk and renamed over ``path``.
    After an error it is left as it is and ``path`` is untouched."""
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    yield tmp
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` (a str as UTF-8) to ``path`` whole or not at all (:func:`replacing`).
    The folder must exist."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        fh.write(raw)
    return Path(path)


def write_json(path: str | Path, obj: Any, **dumps: Any) -> Path:
    """``json.dumps(obj, **dumps)`` and a newline, written by :func:`write_atomic`."""
    return write_atomic(path, json.dumps(obj, **dumps) + "\n")


def file_digest(path: str | Path, n: int = 16) -> str:
    """sha256 of a file's bytes, its first ``n`` hex digits (16: how results, datasets and
    model names record a file), read in 1 MiB pieces (a checkpoint is not held whole)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:n]
