"""On-policy keyframes (DAgger): EAMP's loop in process (real gate, edges, switching law and
SMPC) driven by the shipped student, keyframe at one of its later questions; labelled and
verified like a scripted keyframe. Seed 2000001 (an urban crosswalk) reaches its question."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from eamp.distill.build import BuildConfig, build_dataset
from eamp.distill.dataset import load_records
from eamp.distill.onpolicy import (
    OnPolicyConfig,
    StudentPolicy,
    clip_ticks,
    extract_onpolicy_keyframe,
    make_trigger,
)
from eamp.distill.verify import VerifyConfig
from services.strategy.config import DEFAULT_CHECKPOINT
from services.strategy.student import load_checkpoint
from shared.files import file_digest

SEED = 2_000_001


@pytest.fixture(scope="module")
def loop_parts():
    from services.controller.smpc import SemanticMPC

    mpc = SemanticMPC()
    mpc.time_budget_ms = None
    cfg = OnPolicyConfig()
    return StudentPolicy(str(DEFAULT_CHECKPOINT)), make_trigger(cfg), mpc, cfg


def test_keyframe_is_a_later_question_of_the_loop_and_repeats(loop_parts):
    policy, trigger, mpc, cfg = loop_parts
    kf = extract_onpolicy_keyframe(SEED, "keyframes", policy, trigger, mpc, cfg)
    assert kf is not None
    assert 1 <= kf.query_index <= cfg.max_query
    # the gate asked: its description names a kind and a probability, as in the loop
    assert "(p=" in kf.description
    anomaly = [a for a in kf.world.anomalies if a.onset_s is not None]
    assert anomaly and kf.time_s > min(a.onset_s for a in anomaly) + cfg.requery_s
    assert len(kf.clip_jpeg) == 3 and kf.front_jpeg == kf.clip_jpeg[-1]
    assert len(set(kf.clip_jpeg)) > 1  # three different ticks, not one frame repeated
    assert kf.snapshot.tick == kf.tick == kf.ego.tick

    again = extract_onpolicy_keyframe(SEED, "keyframes", policy, trigger, mpc, cfg)
    assert again is not None
    assert (again.tick, again.query_index, again.description) == (
        kf.tick,
        kf.query_index,
        kf.description,
    )
    assert again.front_jpeg == kf.front_jpeg


def test_the_student_steers_which_states_are_visited(loop_parts):
    """A student that always answers one strategy reaches other states than the shipped one."""
    _, trigger, mpc, cfg = loop_parts

    class Always(StudentPolicy):
        def __init__(self, answer: str) -> None:
            self.answer = answer

        def decide(self, front_jpeg, world, description):
            from shared.messages import Strategy

            return Strategy(self.answer)

    stop = extract_onpolicy_keyframe(SEED, "keyframes", Always("stop"), trigger, mpc, cfg)
    cruise = extract_onpolicy_keyframe(SEED, "keyframes", Always("cruise"), trigger, mpc, cfg)
    assert stop is not None and cruise is not None
    # the first answer is in force for >= 1.3 s before question j >= 1: the ego differs
    assert (stop.tick, stop.ego) != (cruise.tick, cruise.ego)
    assert stop.ego.speed_mps < cruise.ego.speed_mps


def test_onpolicy_build_records_its_student_and_refuses_another(tmp_path):
    out = tmp_path / "op"
    cfg = BuildConfig(
        n_train=1,
        n_heldout=0,
        train_seed0=SEED,
        keyframes="onpolicy",
        student=str(DEFAULT_CHECKPOINT),
        verify=VerifyConfig(horizon_s=4.0),
    )
    card = build_dataset(out, cfg, workers=1)
    (rec,) = load_records(out)
    assert rec["keyframes"] == "onpolicy" and rec["query_index"] >= 1
    assert rec["seed"] == SEED and rec["description"].endswith(")")
    assert rec["label"] == rec["teacher_strategy"] or rec["label_source"] == "best_feasible"
    assert card["keyframes"] == "onpolicy"
    assert card["student"]["sha256_16"] == file_digest(DEFAULT_CHECKPOINT)
    weights = load_checkpoint(DEFAULT_CHECKPOINT).weights_digest
    assert card["student"]["weights_sha256_16"] == weights
    text = (out / "DATASET_CARD.md").read_text()
    assert "DAgger" in text and f"(weights {weights})" in text

    # the same student under another path resumes (models count by their digest)
    copy = tmp_path / "copy.pt"
    copy.write_bytes(DEFAULT_CHECKPOINT.read_bytes())
    same = cfg.model_copy(update={"student": str(copy)})
    card2 = build_dataset(out, same, workers=1, resume=True)
    assert card2["splits"]["train"]["samples"] == 1

    # another student file: its digest differs from the stored one's
    other_student = tmp_path / "other.pt"
    other_student.write_bytes(DEFAULT_CHECKPOINT.read_bytes() + b"\0")
    other = cfg.model_copy(update={"student": str(other_student), "n_train": 2})
    with pytest.raises(ValueError, match="different settings"):
        build_dataset(out, other, workers=1, resume=True)
    # a build from before the gate was recorded used the shipped gate: it resumes
    stored = json.loads((out / "build_config.json").read_text())
    del stored["gate"], stored["gate_sha256_16"]
    (out / "build_config.json").write_text(json.dumps(stored))
    assert build_dataset(out, cfg, workers=1, resume=True)["splits"]["train"]["samples"] == 1

    wrong = cfg.model_copy(update={"student_sha256_16": "0" * 16})
    with pytest.raises(ValueError, match="the configuration says"):
        build_dataset(out, wrong, workers=1, resume=True)


def test_onpolicy_needs_a_student():
    with pytest.raises(ValidationError, match="student"):
        BuildConfig(keyframes="onpolicy")


def test_scripted_build_config_from_before_onpolicy_still_resumes(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "x").write_text("x")
    cfg = BuildConfig(n_train=0, n_heldout=0)
    legacy = json.loads(cfg.model_dump_json())
    for key in ("keyframes", "student", "student_sha256_16", "onpolicy"):
        del legacy[key]
    (out / "build_config.json").write_text(json.dumps(legacy))
    card = build_dataset(out, cfg, workers=1, resume=True)
    assert card["keyframes"] == "scripted" and card["student"] is None


def test_clip_is_k_minus_6_k_minus_3_k_oldest_first():
    assert clip_ticks(20, list(range(14, 21))) == [14, 17, 20]
    assert clip_ticks(20, list(range(10, 22))) == [14, 17, 20]  # newer ticks are not used
    assert clip_ticks(4, [0, 1, 2, 3, 4]) == [1, 4]  # early in an episode: padded later


def test_the_users_trigger_settings_do_not_change_the_loop(monkeypatch):
    monkeypatch.setenv("EAMP_TRIGGER_K", "1")
    monkeypatch.setenv("EAMP_TRIGGER_M", "1")
    monkeypatch.setenv("EAMP_TRIGGER_LATENCY", "measured")
    trigger = make_trigger(OnPolicyConfig())
    assert (trigger.policy.filter.k, trigger.policy.filter.m) == (3, 2)
    assert trigger.latency.latency_ms(999.0) == pytest.approx(333.0)
    with pytest.raises(ValidationError, match="milliseconds"):
        OnPolicyConfig(trigger_latency="measured")
    for bad in ("-5", "inf", "soon"):
        with pytest.raises(ValidationError):
            OnPolicyConfig(trigger_latency=bad)
    assert OnPolicyConfig(trigger_latency="250ms").trigger_latency == "250ms"


def test_onpolicy_builds_default_to_their_own_seeds():
    cfg = BuildConfig(keyframes="onpolicy", student="x.pt")
    assert (cfg.train_seed0, cfg.heldout_seed0) == (2_000_000, 4_000_000)
    assert BuildConfig(keyframes="onpolicy", student="x.pt", train_seed0=5).train_seed0 == 5
    assert BuildConfig().train_seed0 == 0


def test_the_documented_commands_build_fill_and_refuse(tmp_path):
    """`eamp dataset build --keyframes onpolicy`, then `eamp dataset outcomes`, from the CLI."""
    from typer.testing import CliRunner

    from eamp.cli import app

    out = tmp_path / "op"
    run = CliRunner().invoke
    args = ["dataset", "build", "--out", str(out), "--keyframes", "onpolicy", "--n-train", "1"]
    args += ["--n-heldout", "0", "--train-seed0", str(SEED), "--horizon-s", "4", "--workers", "1"]
    res = run(app, args)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout.strip().splitlines()[-1])["train"]["samples"] == 1
    res = run(app, ["dataset", "outcomes", "--data", str(out), "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout.strip().splitlines()[-1])["filled"] in (0, 1)
    (rec,) = load_records(out)
    assert len(rec["outcomes"]) == 6 and rec["best_feasible"] in rec["outcomes"]
    res = run(app, ["dataset", "build", "--out", str(out), "--student", "x.pt"])
    assert res.exit_code == 2 and "onpolicy" in res.output
    bad = ["train", "student", "--kind", "compact", "--data", str(out), "--extra-label", "x"]
    res = run(app, bad)
    assert res.exit_code == 2 and "--extra-data" in res.output
