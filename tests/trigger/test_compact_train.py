"""The compact gate learns from a tiny rendered set, and the shipped checkpoint loads.

Real pipeline: the world simulator renders clips (JPEG round trip), labels come from the
ground-truth anomaly intervals, a GateNet trains from scratch (seeded, 2 threads) and is
judged on clips of *held-out* seeds it never saw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.trigger.dataset import EpisodeSpec, label_clip, render_clips
from services.trigger.train import TrainConfig, evaluate, save_checkpoint, train_gate

# logistics-easy: a jaywalker and a two-wheeler cut-in within the first ~12 s
TRAIN = [EpisodeSpec("logistics-easy", s) for s in range(4)]
VAL = [EpisodeSpec("logistics-easy", 500)]
HELD_OUT = [EpisodeSpec("logistics-easy", 1000), EpisodeSpec("logistics-easy", 1001)]
MAX_TIME_S = 16.0


def balanced_accuracy(probs: np.ndarray, labels: np.ndarray, weight: np.ndarray) -> float:
    y = labels.max(axis=1) > 0
    keep = (weight.min(axis=1) > 0) | y
    pred = probs.max(axis=1) >= 0.5
    y, pred = y[keep], pred[keep]
    return 0.5 * (float((pred[y]).mean()) + float((~pred[~y]).mean()))


def test_labels_follow_the_ground_truth_intervals() -> None:
    kinds = ("jaywalk", "hard_brake")
    rec = [("hard_brake", 10.0, 10.5), ("cut_in", 3.0, 4.0)]
    assert label_clip(9.9, rec, kinds)[0].tolist() == [0, 0]
    assert label_clip(10.0, rec, kinds)[0].tolist() == [0, 1]
    assert label_clip(11.4, rec, kinds)[0].tolist() == [0, 1]  # end + 1 s still positive
    lab, w = label_clip(12.0, rec, kinds)  # end + 1..2 s: no loss either way
    assert lab.tolist() == [0, 0] and w.tolist() == [1, 0]
    assert label_clip(3.5, rec, kinds)[0].tolist() == [0, 0]  # cut_in is not counted here


@pytest.fixture(scope="module")
def data():
    kw = {"max_time_s": MAX_TIME_S}
    return render_clips(TRAIN, **kw), render_clips(VAL, **kw), render_clips(HELD_OUT, **kw)


def test_compact_gate_learns_and_round_trips(data, tmp_path: Path) -> None:
    import torch

    from services.trigger.backends.compact import CompactGate
    from services.trigger.model import GateNet, ModelConfig

    train, val, test = data
    assert train.labels.sum() > 20 and test.labels.sum() > 5  # both classes present
    cfg = ModelConfig(image_channels=8, object_hidden=32, head_hidden=32, kinds=train.kinds)
    torch.manual_seed(0)
    untrained, _ = evaluate(GateNet(cfg), test)
    net, hist = train_gate(
        train, val, cfg, TrainConfig(epochs=20, patience=6, seed=0, threads=1), progress=False
    )
    assert hist["history"][-1]["train_loss"] < hist["history"][0]["train_loss"]
    _, probs = evaluate(net, test)
    bacc = balanced_accuracy(probs, test.labels, test.weight)
    assert bacc >= 0.75, f"held-out balanced accuracy {bacc:.3f}"
    chance = balanced_accuracy(evaluate(GateNet(cfg), test)[1], test.labels, test.weight)
    assert bacc > chance + 0.15
    assert untrained["clips"] == len(test)

    # the saved checkpoint loads into the backend and gives the same probabilities
    path = tmp_path / "gate.pt"
    save_checkpoint(net, path, {"test": True})
    assert path.with_suffix(".json").is_file()
    gate = CompactGate(path)
    batch = [
        {
            "image": test.image[i].astype(np.float32) / 255.0,
            "objects": test.objects[i],
            "mask": test.mask[i],
            "ego": test.ego[i],
        }
        for i in range(8)
    ]
    np.testing.assert_allclose(gate.probabilities(batch), probs[:8], atol=1e-4)


def test_shipped_checkpoint_loads_and_is_small() -> None:
    from services.trigger.backends.compact import CompactGate
    from services.trigger.settings import DEFAULT_CHECKPOINT
    from shared.messages import EventKind

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint yet (eamp train gate)")
    assert DEFAULT_CHECKPOINT.stat().st_size < 5 * 1024 * 1024
    gate = CompactGate(DEFAULT_CHECKPOINT, kinds=[EventKind.HARD_BRAKE])
    assert [gate.cfg.kinds[i] for i in gate.kind_index] == ["hard_brake"]


@pytest.mark.parametrize(
    ("change", "field"),
    [({"image_chanels": 16}, "image_chanels"), ({"head_hidden": 0}, "head_hidden")],
)
def test_a_gate_checkpoint_of_another_shape_is_refused_naming_the_field(
    change: dict, field: str, tmp_path
) -> None:
    """The stored config is validated: a misspelt or impossible field is named (a zero width
    used to build a gate with no units)."""
    import torch

    from services.trigger.backends.compact import CheckpointError, load_checkpoint
    from services.trigger.settings import DEFAULT_CHECKPOINT

    ckpt = torch.load(DEFAULT_CHECKPOINT, weights_only=True)
    ckpt["config"] = {**ckpt["config"], **change}
    bad = tmp_path / "gate.pt"
    torch.save(ckpt, bad)
    with pytest.raises(CheckpointError, match=field):
        load_checkpoint(bad)


def test_a_gate_save_that_fails_midway_leaves_the_old_checkpoint_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A save is written beside the checkpoint and renamed over it only once complete, so
    Ctrl-C or a full disk during ``eamp train gate`` does not leave a truncated gate."""
    import torch

    from services.trigger.backends.compact import load_checkpoint
    from services.trigger.model import GateNet, ModelConfig

    cfg = ModelConfig(image_channels=4, object_hidden=8, head_hidden=8, kinds=["hard_brake"])
    torch.manual_seed(0)
    path = tmp_path / "gate.pt"
    save_checkpoint(GateNet(cfg), path, {"first": True})
    before = path.read_bytes()

    def half_written(obj: object, f: Path) -> None:
        Path(f).write_bytes(b"PK\x03\x04 half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", half_written)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(GateNet(cfg), path, {"second": True})
    assert path.read_bytes() == before
    load_checkpoint(path)
