"""shared.files: a file written whole or not at all."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shared.files import file_digest, replacing, write_atomic, write_json


def test_write_atomic_replaces_the_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    p = tmp_path / "table.md"
    p.write_text("old")
    assert write_atomic(p, "new ↑\n") == p
    assert p.read_bytes() == "new ↑\n".encode()  # a str as UTF-8
    write_atomic(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    assert sorted(tmp_path.iterdir()) == [p]


def test_write_json_is_json_dumps_and_a_newline(tmp_path: Path) -> None:
    obj = {"b": [1.5, None], "a": "é"}
    p = write_json(tmp_path / "rows.json", obj, indent=1, sort_keys=True)
    assert p.read_text(encoding="utf-8") == json.dumps(obj, indent=1, sort_keys=True) + "\n"


def test_a_failed_write_leaves_the_old_file(tmp_path: Path) -> None:
    """The temporary is the target's name and ``.tmp`` (what ``eamp run`` clears)."""
    p = tmp_path / "trace.jsonl"
    p.write_text("old")
    with pytest.raises(RuntimeError), replacing(p) as tmp:
        assert tmp == tmp_path / "trace.jsonl.tmp"
        tmp.write_text("half")
        raise RuntimeError("cut off")
    assert p.read_text() == "old"


def test_file_digest_is_the_head_of_the_sha256_of_the_bytes(tmp_path: Path) -> None:
    import hashlib

    p = tmp_path / "weights.pt"
    p.write_bytes(bytes(range(256)) * 5000)  # more than one 1 MiB piece
    full = hashlib.sha256(p.read_bytes()).hexdigest()
    assert file_digest(p) == full[:16] and file_digest(str(p), n=64) == full
