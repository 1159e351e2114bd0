"""The compact student: preprocessing, NLL training, checkpoints (real torch, tiny)."""

from __future__ import annotations

import random

import pytest
import torch

from services.strategy import student as st
from services.strategy.synthetic import synthetic_image, synthetic_samples
from shared.messages import EgoState, ObjectClass, ObjectList, TrackedObject

CFG = st.StudentConfig(image_width=48, image_height=32, channels=(8, 16, 16), hidden=16)


def _ego(speed: float = 2.0) -> EgoState:
    return EgoState(sim_time_s=0, tick=0, x_m=0, y_m=0, yaw_rad=0, speed_mps=speed)


def test_preprocess_shapes_and_scaling():
    img = synthetic_image(1, random.Random(0), (100, 80))
    x, e = st.preprocess(img, _ego(5.0), CFG)
    assert x.shape == (3, 32, 48) and x.dtype == torch.float32
    n = 3 + len(st.EVENT_KINDS) + CFG.object_slots * st.object_features(CFG)
    assert e.shape == (n,) == (st.state_size(CFG),)
    assert e[:3].tolist() == pytest.approx([0.5, 0.0, 0.0])
    assert not e[3:].any()  # no description, no objects: empty kind and slots
    xb, eb = st.preprocess_batch([img, img], [_ego(), _ego()], CFG)
    assert xb.shape == (2, 3, 32, 48) and eb.shape == (2, n)
    assert torch.equal(xb[0], x)
    with pytest.raises(ValueError, match="one of each per sample"):
        st.preprocess_batch([img, img], [_ego(), _ego()], CFG, descriptions=["x"])


def test_event_kind_is_read_from_gate_and_teacher_descriptions():
    assert st.event_kind_of("hard_brake (p=0.93)") == "hard_brake"
    assert st.event_kind_of("jaywalk: pedestrian stepping out") == "jaywalk"
    assert st.event_kind_of("Looks like a cut_in, then slow_traffic") == "cut_in"
    assert st.event_kind_of("a pedestrian") is None
    onehot = st.kind_array("static_obstacle: cargo on the lane")
    assert onehot.sum() == 1.0 and onehot[st.EVENT_KINDS.index("static_obstacle")] == 1.0


def _obj(i: int, x: float, y: float, vx: float = 0.0, cls=ObjectClass.CAR) -> TrackedObject:
    return TrackedObject(
        id=i,
        cls=cls,
        x_m=x,
        y_m=y,
        yaw_rad=0,
        vx_mps=vx,
        vy_mps=0.0,
        length_m=4.0,
        width_m=2.0,
        confidence=0.9,
    )


def test_objects_are_in_the_ego_frame_nearest_first_within_the_window():
    import math

    # ego at (10, 5) heading +y: world +y is ego forward (x), world -x is ego left (y)
    ego = EgoState(sim_time_s=0, tick=0, x_m=10, y_m=5, yaw_rad=math.pi / 2, speed_mps=2)
    objs = ObjectList(
        sim_time_s=0,
        tick=0,
        objects=[
            _obj(1, 10, 25, cls=ObjectClass.PEDESTRIAN),  # 20 m ahead
            _obj(2, 8, 10, vx=-3.0),  # 5 m ahead, 2 m left, moving left at 3 m/s
            _obj(3, 10, -20),  # 25 m behind: outside the window
        ],
    )
    a = st.object_array(objs, ego, 3).reshape(3, st.OBJECT_FEATURES)
    nc = len(st.OBJECT_CLASSES)
    first, second, third = a
    assert first[st.OBJECT_CLASSES.index("car")] == 1.0
    # confidence, x/20, y/4, vx/10, vy/3, length/5, width/3, present
    assert first[nc:].tolist() == pytest.approx([0.9, 0.25, 0.5, 0.0, 1.0, 0.8, 2 / 3, 1.0])
    assert second[st.OBJECT_CLASSES.index("pedestrian")] == 1.0
    assert second[nc + 1] == pytest.approx(1.0) and second[-1] == 1.0
    assert not third.any()  # only two objects inside the window: the last slot is empty


def test_relative_features_are_the_gap_clearance_closing_approach_and_ttc():
    ego = EgoState(sim_time_s=0, tick=0, x_m=0, y_m=0, yaw_rad=0, speed_mps=6.0)
    # ego 1.6 x 0.9 m (defaults); object 4 x 2 m, 10 m ahead, 3 m to the left, moving at
    # 2 m/s forward and 1 m/s towards the ego's line (to the right)
    gap, clear, closing, approach, ttc, width = st.relative_features(
        ego, 10.0, 3.0, 2.0, -1.0, 4.0, 2.0
    )
    assert gap * 2.5 == pytest.approx(10.0 - (1.6 + 4.0) / 2)  # bumper to bumper
    assert clear * 1.0 == pytest.approx(3.0 - (0.9 + 2.0) / 2)
    assert closing * 2.0 == pytest.approx(4.0)
    assert approach == pytest.approx(1.0)
    assert ttc * st.TTC_CAP_S == pytest.approx(7.2 / 4.0)
    assert width == 2.0
    # pulling away: TTC is the cap
    assert st.relative_features(ego, 10.0, 0.0, 9.0, 0.0, 4.0, 2.0)[4] == 1.0
    # one continuous gap: negative once the bodies overlap lengthwise, on either side of
    # the ego's centre, and behind; no TTC then, so a car just passed never looks like one
    # about to be hit
    for x in (1.0, -0.01, -2.0, -6.0):
        beside = st.relative_features(ego, x, 3.5, 2.0, 0.0, 4.0, 2.0)
        assert beside[0] * 2.5 == pytest.approx(x - 2.8) and beside[4] == 1.0, x
    # in the state vector they sit before each slot's "present" flag
    objs = ObjectList(sim_time_s=0, tick=0, objects=[_obj(1, 10, 3, vx=2.0)])
    row = st.object_array(objs, ego, 1, relative=True)
    assert row.shape == (st.OBJECT_FEATURES + st.RELATIVE_FEATURES,)
    assert row[-1] == 1.0 and row[-2 - st.RELATIVE_FEATURES] == pytest.approx(2.0 / 3)  # width/3
    assert row[-1 - st.RELATIVE_FEATURES] == pytest.approx(7.2 / 2.5)  # then the gap


def test_ensemble_is_the_mean_of_its_members_and_round_trips(tmp_path):
    torch.manual_seed(0)
    nets = [st.StudentNet(CFG).eval() for _ in range(3)]
    ens = st.StudentEnsemble(nets)
    x, e = st.preprocess(synthetic_image(2, random.Random(1)), _ego(), CFG)
    mean = torch.stack([n.predict_proba(x[None], e[None]) for n in nets]).mean(0)
    assert torch.allclose(ens.predict_proba(x[None], e[None]), mean, atol=1e-6)
    path = st.save_checkpoint(tmp_path / "ens.pt", ens, {"name": "ens"})
    loaded = st.load_checkpoint(path)
    assert isinstance(loaded.model, st.StudentEnsemble) and len(loaded.model.members) == 3
    assert torch.allclose(loaded.model.predict_proba(x[None], e[None]), mean, atol=1e-6)
    other = st.StudentNet(st.StudentConfig(image_width=32, image_height=32))
    with pytest.raises(ValueError, match="share one StudentConfig"):
        st.StudentEnsemble([nets[0], other])
    # a one-member ensemble is saved as the net it is, and loads back as that net
    one = st.save_checkpoint(tmp_path / "one.pt", st.StudentEnsemble(nets[:1]), {})
    single = st.load_checkpoint(one).model
    assert isinstance(single, st.StudentNet)
    assert torch.allclose(
        single.predict_proba(x[None], e[None]), nets[0].predict_proba(x[None], e[None])
    )


def test_checkpoints_written_before_relative_features_still_load(tmp_path):
    old_cfg = st.StudentConfig(
        image_width=48, image_height=32, channels=(8, 16, 16), hidden=16, relative_features=False
    )
    path = st.save_checkpoint(tmp_path / "old.pt", st.StudentNet(old_cfg), {})
    payload = torch.load(path, weights_only=True)
    del payload["config"]["relative_features"], payload["members"]
    payload["format_version"] = 2
    torch.save(payload, path)
    loaded = st.load_checkpoint(path)
    assert loaded.config == old_cfg and isinstance(loaded.model, st.StudentNet)
    payload["format_version"] = 9
    torch.save(payload, path)
    with pytest.raises(st.CheckpointError, match="checkpoint format 9, this code reads 2, 3"):
        st.load_checkpoint(path)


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


def test_set_encoder_ignores_slot_order_and_empty_slots():
    torch.manual_seed(0)
    model = st.StudentNet(CFG).eval()
    assert model.set_objects
    img, _ = st.preprocess(synthetic_image(0, random.Random(0)), _ego(), CFG)
    ego = EgoState(sim_time_s=0, tick=0, x_m=0, y_m=0, yaw_rad=0, speed_mps=3)
    objs = ObjectList(sim_time_s=0, tick=0, objects=[_obj(1, 8, 0), _obj(2, 15, 3.5, vx=2)])
    state = torch.from_numpy(st.state_array(ego, CFG, objs, "cut_in"))
    n = len(state) - CFG.object_slots * st.object_features(CFG)
    slots = state[n:].reshape(CFG.object_slots, -1)
    swapped = torch.cat([state[:n], slots[[1, 0, *range(2, CFG.object_slots)]].reshape(-1)])
    with torch.no_grad():
        a, b = model(img[None], state[None]), model(img[None], swapped[None])
        empty = model(img[None], torch.cat([state[:n], torch.zeros_like(state[n:])])[None])
    assert torch.allclose(a, b, atol=1e-6)
    assert not torch.allclose(a, empty)  # the objects do reach the output


def test_event_kind_of_reads_the_leading_kind_and_skips_negated_mentions():
    from services.strategy.descriptions import event_kind_of

    assert event_kind_of("hard_brake (p=0.93)") == "hard_brake"
    assert event_kind_of("jaywalk: pedestrian crossing") == "jaywalk"
    assert event_kind_of("low-confidence unknown object") is None
    assert event_kind_of("no cut_in ahead, a static_obstacle in lane") == "static_obstacle"
    assert event_kind_of("not a jaywalk") is None
    assert event_kind_of("a cut_in, then no jaywalk") == "cut_in"


def _kind_samples(n: int) -> list:
    """Same image; the description decides: jaywalk -> yield, cut_in -> follow, and a calm
    description that names no kind -> cruise (as in the dataset, where only calm keyframes
    name no kind)."""
    image = synthetic_image(0, random.Random(0))
    groups = [("jaywalk (p=0.9)", "yield"), ("cut_in (p=0.9)", "follow"), ("", "cruise")]
    return [
        st.StudentSample(
            image, _ego(2.0), st.Strategy(groups[i % 3][1]), description=groups[i % 3][0]
        )
        for i in range(n)
    ]


def test_kind_dropout_teaches_the_student_that_no_kind_is_not_a_calm_scene():
    """Without dropout a query that names no kind (PCS, OCP) reads as calm: cruise. Trained
    with the kind hidden half the time, such a query gets the mix of everything that can look
    like it, and a named kind still decides."""
    samples = _kind_samples(36)
    image = samples[0].image

    def proba(res, description: str) -> dict:
        img, state = st.preprocess(image, _ego(2.0), CFG, description=description)
        p = res.model.predict_proba(img[None], state[None])[0]
        return {c: float(p[st.CLASSES.index(c)]) for c in ("yield", "follow", "cruise")}

    kw = dict(config=CFG, epochs=40, batch_size=8, seed=0)
    plain = st.train_student(samples, **kw)
    mixed = st.train_student(samples, kind_dropout=0.5, **kw)
    blind = "low-confidence unknown object"
    assert proba(plain, blind)["cruise"] > 0.8
    assert proba(mixed, blind)["cruise"] < 0.7
    assert proba(mixed, blind)["yield"] + proba(mixed, blind)["follow"] > 0.3
    assert proba(mixed, "jaywalk (p=0.9)")["yield"] > 0.7
    assert proba(mixed, "cut_in (p=0.9)")["follow"] > 0.7


def test_kind_dropout_must_be_a_probability():
    with pytest.raises(ValueError, match="kind_dropout"):
        st.train_student(_kind_samples(4), config=CFG, epochs=1, kind_dropout=1.0)


def test_features_beyond_float32_are_the_bound_without_an_overflow_warning() -> None:
    """An ego or object far out of range (a bad upstream, not a crash): each feature is
    bounded to [-5, 5] before the float32 cast, so no overflow is warned about."""
    import warnings

    cfg = st.StudentConfig(relative_features=True)
    ego = _ego(speed=1e300)
    far = TrackedObject(
        id=1,
        cls=ObjectClass.CAR,
        x_m=5.0,
        y_m=0.5,
        yaw_rad=0.0,
        vx_mps=1e300,
        vy_mps=0.0,
        length_m=4.0,
        width_m=1.8,
        confidence=0.9,
    )
    objects = ObjectList(sim_time_s=0, tick=0, objects=[far])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # RuntimeWarning: overflow encountered in cast
        x = st.state_array(ego, cfg, objects, "a car brakes hard")
    assert x.dtype.name == "float32" and float(abs(x).max()) == 5.0
    assert x[cfg.ego_features.index("speed")] == 5.0
