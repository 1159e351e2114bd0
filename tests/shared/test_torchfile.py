"""shared.torchfile: a checkpoint torch cannot read is one line that says why."""

from __future__ import annotations

import io
import pathlib
from pathlib import Path

import pytest
import torch

from shared.torchfile import load_weights_only


class UnreadableError(ValueError):
    pass


def _written(path: Path, obj: object) -> Path:
    torch.save(obj, path)
    return path


def _bad_files(tmp: Path) -> dict[str, tuple[Path, str]]:
    good = io.BytesIO()
    torch.save({"w": torch.zeros(3)}, good)
    (tmp / "cut.pt").write_bytes(good.getvalue()[:200])
    (tmp / "text.pt").write_bytes(b"not a torch file")
    objects = _written(tmp / "objects.pt", {"where": pathlib.PurePosixPath("/x")})
    return {
        "objects": (objects, "other than tensors and plain containers: pathlib.PurePosixPath"),
        "text": (tmp / "text.pt", "not a file torch.save wrote"),
        "cut": (tmp / "cut.pt", "failed reading zip archive"),
        "missing": (tmp / "none.pt", "No such file"),
    }


def test_tensors_and_plain_containers_load() -> None:
    buf = io.BytesIO()
    torch.save({"w": torch.ones(2), "cfg": {"n": 3, "names": ["a"]}}, buf)
    buf.seek(0)
    got = load_weights_only(buf, UnreadableError)  # type: ignore[arg-type]
    assert got["cfg"] == {"n": 3, "names": ["a"]} and torch.equal(got["w"], torch.ones(2))


@pytest.mark.parametrize("case", ["objects", "text", "cut", "missing"])
def test_an_unreadable_file_is_one_line_naming_it_and_why(tmp_path: Path, case: str) -> None:
    path, why = _bad_files(tmp_path)[case]
    with pytest.raises(UnreadableError) as err:
        load_weights_only(path, UnreadableError)
    msg = str(err.value)
    assert msg.startswith(f"{path}: not a readable torch checkpoint (") and why in msg
    assert "\n" not in msg and "\x1b" not in msg
    assert "weights_only" not in msg and "arbitrary code" not in msg  # no advice to load unsafely
