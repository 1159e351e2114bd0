"""The compact student: preprocessing, NLL training, checkpoints (real torch, tiny)."""

from __future__ import annotations

import random

import pytest
import torch

from services.strategy import student as st
from services.strategy.synthetic import synthetic_image, synthetic_samples
from shared.messages import EgoState

CFG = st.StudentConfig(image_width=48, image_height=32, channels=(8, 16, 16), hidden=16)


def _ego(speed: float = 2.0) -> EgoState:
    return EgoState(sim_time_s=0, tick=0, x_m=0, y_m=0, yaw_rad=0, speed_mps=speed)


def test_preprocess_shapes_and_scaling():
    img = synthetic_image(1, random.Random(0), (100, 80))
    x, e = st.preprocess(img, _ego(5.0), CFG)
    assert x.shape == (3, 32, 48) and x.dtype == torch.float32
    assert e.tolist() == pytest.approx([0.5, 0.0, 0.0])
    xb, eb = st.preprocess_batch([img, img], [_ego(), _ego()], CFG)
    assert xb.shape == (2, 3, 32, 48) and eb.shape == (2, 3)
    assert torch.equal(xb[0], x)


def test_ego_features_are_clipped():
    _, e = st.preprocess(synthetic_image(0, random.Random(0)), _ego(1e9), CFG)
    assert e[0] == 5.0


def test_training_lowers_the_nll_and_is_seeded():
    train, val = synthetic_samples(36, seed=3), synthetic_samples(12, seed=4)
    a = st.train_student(train, val_samples=val, config=CFG, epochs=4, seed=7)
    b = st.train_student(train, val_samples=val, config=CFG, epochs=4, seed=7)
    assert a.history[-1].train_loss < a.history[0].train_loss
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    assert a.best_val_loss == min(h.val_loss for h in a.history)


def test_checkpoint_round_trip_keeps_outputs(tmp_path):
    res = st.train_student(synthetic_samples(12), config=CFG, epochs=1, seed=0)
    path = st.save_checkpoint(tmp_path / "s.pt", res.model, {"name": "x", "epochs": 1})
    loaded = st.load_checkpoint(path)
    assert loaded.meta == {"name": "x", "epochs": 1} and loaded.config == CFG
    x, e = st.preprocess(synthetic_image(2, random.Random(1)), _ego(), CFG)
    p0 = res.model.predict_proba(x[None], e[None])
    p1 = loaded.model.predict_proba(x[None], e[None])
    assert torch.allclose(p0, p1) and p1.sum().item() == pytest.approx(1.0)


def test_checkpoint_errors_say_what_is_wrong(tmp_path):
    with pytest.raises(st.CheckpointError, match="no student checkpoint"):
        st.load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not torch")
    with pytest.raises(st.CheckpointError, match="not a readable torch checkpoint"):
        st.load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(st.CheckpointError, match="not an EAMP student checkpoint"):
        st.load_checkpoint(other)
    with pytest.raises(ValueError, match="JSON"):
        st.save_checkpoint(tmp_path / "m.pt", st.StudentNet(CFG), {"bad": object()})


def test_batched_predict_matches_single_predictions():
    res = st.train_student(synthetic_samples(12), config=CFG, epochs=1, seed=0)
    samples = synthetic_samples(5, seed=9)
    batched = st.predict(res.model, [s.image for s in samples], [s.ego for s in samples], 2)
    for s, dist in zip(samples, batched, strict=True):
        x, e = st.preprocess(s.image, s.ego, CFG)
        single = st.distribution(res.model.predict_proba(x[None], e[None])[0])
        assert dist.keys() == single.keys()
        assert all(abs(dist[k] - single[k]) < 1e-5 for k in dist)
