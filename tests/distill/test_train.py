"""The compact trainer learns a tiny set; the checkpoint and its card load back."""

from __future__ import annotations

import json

import pytest

from eamp.distill.dataset import DatasetError
from eamp.distill.train import train_compact


def test_compact_student_learns_a_tiny_set(synthetic_dataset, tmp_path):
    from services.strategy.student import load_checkpoint

    out = tmp_path / "student.pt"
    card = train_compact(synthetic_dataset, out, epochs=12, lr=3e-3, patience=12, seed=0, threads=1)
    hist = card["history"]
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    # 3 balanced classes: chance is 1/3
    assert card["final"]["train_acc"] > 0.6
    assert card["n_val"] > 0 and card["final"]["val_loss"] is not None
    loaded = load_checkpoint(out)
    assert loaded.meta["name"] == card["name"]
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["best_epoch"] == card["best_epoch"] and side["params"] > 0
    assert out.stat().st_size < 5_000_000


def test_compact_training_is_seeded(synthetic_dataset, tmp_path):
    a = train_compact(synthetic_dataset, tmp_path / "a.pt", epochs=2, seed=3, threads=1)
    b = train_compact(synthetic_dataset, tmp_path / "b.pt", epochs=2, seed=3, threads=1)
    assert a["history"] == b["history"]


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="no manifest"):
        train_compact(tmp_path / "nothing", tmp_path / "x.pt")
