"""A tiny dataset build end to end: real world, real SMPC rollouts, a rejected proposal, resume.

Seeds are chosen from the default build: at train seed 92 the privileged teacher proposes
``stop`` in the path of a jaywalker who keeps walking (the rollout collides); seeds 93 and 94
verify. (Until the controller's references joined their path from the ego, seed 21, an
overtake, was the rejected example; its lane change now verifies.)
"""

from __future__ import annotations

import gzip
import json
import pickle

from eamp.distill.build import BuildConfig, build_dataset, read_jsonl
from eamp.distill.dataset import load_records
from eamp.distill.verify import VerifyConfig


def test_tiny_build_rejects_an_infeasible_proposal_and_resumes(tmp_path):
    out = tmp_path / "ds"
    cfg = BuildConfig(
        n_train=1,
        n_heldout=1,
        train_seed0=92,
        heldout_seed0=1_000_009,
        train_label="teacher",
        verify=VerifyConfig(horizon_s=4.0),
    )
    seen = []
    card = build_dataset(out, cfg, workers=1, on_result=lambda r, c: seen.append(r))
    rejected = read_jsonl(out / "rejections.jsonl")
    assert [(r["split"], r["seed"]) for r in rejected] == [("train", 92)]
    rej = rejected[0]
    assert rej["teacher_strategy"] == "stop"  # halts in the path of a jaywalker who goes on
    assert rej["verification"]["feasible"] is False
    assert rej["reason"] in ("collision", "low_ttc", "low_clearance", "road_departure")
    recs = load_records(out)
    assert {(r["split"], r["seed"]) for r in recs} == {("train", 93), ("heldout", 1_000_009)}
    for r in recs:
        assert r["verification"]["feasible"] or r["split"] == "heldout"
        assert r["label"] == r["teacher_strategy"] or r["label_source"] == "best_feasible"
        assert len(r["clip"]) == 3 and r["front_image"] == r["clip"][-1]
        assert (out / r["front_image"]).read_bytes()[:2] == b"\xff\xd8"  # JPEG
        with gzip.open(out / r["snapshot"], "rb") as fh:
            snap = pickle.load(fh)
        assert snap.seed == r["seed"] and snap.tick == r["tick"]
        assert r["ego"]["tick"] == r["tick"]
    tr = card["splits"]["train"]
    assert tr["samples"] == 1 and tr["proposals_rejected"] == 1
    assert tr["proposal_rejection_rate"] == 0.5
    assert "train" in (out / "DATASET_CARD.md").read_text()

    # resume with a larger quota: processed seeds are not redone, the next one is added
    card2 = build_dataset(out, cfg.model_copy(update={"n_train": 2}), workers=2, resume=True)
    recs2 = load_records(out)
    assert [r["seed"] for r in recs2 if r["split"] == "train"] == [93, 94]
    assert len(read_jsonl(out / "rejections.jsonl")) == 1
    assert card2["splits"]["train"]["samples"] == 2
    lines = (out / "manifest.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["id"] == recs[0]["id"]  # earlier lines untouched


def test_verified_train_label_relabels_a_rejected_proposal(tmp_path):
    out = tmp_path / "ds"
    cfg = BuildConfig(n_train=1, n_heldout=0, train_seed0=92, verify=VerifyConfig(horizon_s=4.0))
    assert cfg.train_label == "verified"
    card = build_dataset(out, cfg, workers=1)
    (rec,) = load_records(out)
    assert rec["seed"] == 92 and rec["teacher_strategy"] == "stop"
    assert rec["teacher_feasible"] is False and rec["label_source"] == "best_feasible"
    assert rec["label"] != "stop"
    assert rec["outcomes"][rec["label"]]["feasible"] is True
    assert rec["label"] == rec["best_feasible"]
    tr = card["splits"]["train"]
    assert tr["samples"] == 1 and tr["proposals_rejected"] == 1
    assert tr["per_label_source"] == {"best_feasible": 1}
    assert "best feasible" in card["label_rule"]["train"]
    md = (out / "DATASET_CARD.md").read_text()
    assert "## heldout\n\n- none (0 samples asked for" in md  # no made-up seed range
    assert "- samples: 1 (seeds 92..92, 1 processed)" in md
    assert "one solve per world tick" in md  # the default verifies at the deployed rate
    assert "the strategy holds for the whole rollout" in md
    assert card["verification"]["control_every"] == 1
    assert "released_s" not in rec["verification"]  # the records of the builds before


def test_existing_output_needs_resume_and_same_settings(tmp_path):
    import pytest

    out = tmp_path / "ds"
    out.mkdir()
    (out / "x").write_text("x")
    cfg = BuildConfig(n_train=0, n_heldout=0)
    with pytest.raises(FileExistsError, match="--resume"):
        build_dataset(out, cfg, workers=1)
    (out / "build_config.json").write_text(cfg.model_dump_json())
    other = cfg.model_copy(update={"teacher": "cloud"})
    with pytest.raises(ValueError, match="different settings \\(teacher 'privileged', now 'cloud'"):
        build_dataset(out, other, workers=1, resume=True)
    # without a held-out split, before and now, its first seed does not matter
    moved = cfg.model_copy(update={"heldout_seed0": cfg.heldout_seed0 + 5})
    assert build_dataset(out, moved, workers=1, resume=True)["splits"]["heldout"]["samples"] == 0

    # a build made before --train-label existed used the strict rule: not resumable as verified
    legacy = json.loads(cfg.model_dump_json())
    del legacy["train_label"]
    (out / "build_config.json").write_text(json.dumps(legacy))
    legacy_msg = r"different settings \(train_label 'teacher', now 'verified'"  # read as teacher
    with pytest.raises(ValueError, match=legacy_msg):
        build_dataset(out, cfg, workers=1, resume=True)


def test_outcomes_filled_later_equal_the_builds_own(tmp_path):
    from eamp.distill.outcomes import fill_outcomes

    base = dict(n_train=1, n_heldout=0, train_seed0=93, verify=VerifyConfig(horizon_s=4.0))
    later, full = tmp_path / "later", tmp_path / "full"
    build_dataset(later, BuildConfig(**base), workers=1)
    build_dataset(full, BuildConfig(**base, all_strategies=True), workers=1)
    (rec,) = load_records(later)
    assert "outcomes" not in rec  # s* verified: nothing else was rolled out
    assert fill_outcomes(later, workers=1) == {"filled": 1, "already": 0, "records": 1}
    (filled,) = load_records(later)
    (stored,) = load_records(full)
    assert filled["outcomes"] == stored["outcomes"]
    for key in ("best_feasible", "regret"):
        assert filled[key] == stored[key]
    assert filled["outcomes"][filled["teacher_strategy"]] == rec["verification"]
    assert fill_outcomes(later, workers=1)["filled"] == 0  # resumable: nothing left to do
    # two builds of one keyframe store the same bytes, snapshot included (in one process: a
    # pickled set's order follows the process's string hashing, docs/distillation.md)
    for rel in [rec["snapshot"], *rec["clip"]]:
        assert (later / rel).read_bytes() == (full / rel).read_bytes(), rel
    assert (later / rec["snapshot"]).read_bytes()[4:8] == bytes(4)  # gzip's time stamp: none
    card = json.loads((later / "dataset_card.json").read_text())
    assert card["splits"]["heldout"]["seed_range"] is None  # none asked for, none processed


def test_a_second_writer_is_refused(tmp_path):
    import pytest

    from eamp.distill.build import dataset_lock
    from eamp.distill.outcomes import fill_outcomes

    out = tmp_path / "ds"
    with dataset_lock(out):
        with pytest.raises(ValueError, match="writing to it"):
            build_dataset(out, BuildConfig(n_train=0, n_heldout=0), workers=1)
        with pytest.raises(ValueError, match="writing to it"):
            fill_outcomes(out, workers=1)
    card = build_dataset(out, BuildConfig(n_train=0, n_heldout=0), workers=1)  # lock released
    assert card["splits"]["train"]["samples"] == 0


def test_build_cli_defaults_are_the_verify_config_defaults():
    """The CLI repeats VerifyConfig's defaults as literals (it imports nothing heavy at
    start-up); this keeps the two from drifting apart."""
    import typer

    from eamp.cli import app
    from eamp.distill.verify import VerifyConfig

    build = typer.main.get_command(app).commands["dataset"].commands["build"]
    defaults = {p.name: p.default for p in build.params}
    model = VerifyConfig()
    assert defaults["horizon_s"] == model.horizon_s
    assert defaults["control_every"] == model.control_every
    assert defaults["release_after_event_s"] == model.release_after_event_s


def test_a_build_records_its_controller_and_refuses_another(tmp_path, caplog):
    import pytest

    from eamp.distill.build import read_build_config
    from eamp.distill.outcomes import fill_outcomes
    from services.controller.config import config_digest, load_config

    out = tmp_path / "ds"
    cfg = BuildConfig(n_train=0, n_heldout=0)
    card = build_dataset(out, cfg, workers=1)
    shipped = config_digest(load_config())
    assert read_build_config(out).controller_sha256_16 == shipped
    assert card["controller_sha256_16"] == shipped and card["code_versions"] == [
        card["code_version"]
    ]
    assert f"controller config: `{shipped}`" in (out / "DATASET_CARD.md").read_text()
    # verified under another controller configuration: neither resumed nor filled in
    stored = json.loads((out / "build_config.json").read_text())
    (out / "build_config.json").write_text(json.dumps({**stored, "controller_sha256_16": "0" * 16}))
    with pytest.raises(ValueError, match=f"controller_sha256_16 '{'0' * 16}', now '{shipped}'"):
        build_dataset(out, cfg, workers=1, resume=True)
    with pytest.raises(ValueError, match=f"controller config {'0' * 16}, the packaged one"):
        fill_outcomes(out, workers=1)
    with pytest.raises(ValueError, match="the configuration says"):
        BuildConfig(controller_sha256_16="1" * 16).pinned()
    # from before the digest was recorded: resumes with a warning, and claims none after
    (out / "build_config.json").write_text(json.dumps({**stored, "controller_sha256_16": None}))
    old_card = json.loads((out / "dataset_card.json").read_text())
    del old_card["code_versions"]  # and a card from before the code versions were kept
    (out / "dataset_card.json").write_text(json.dumps(old_card))
    card = build_dataset(out, cfg, workers=1, resume=True)
    assert card["controller_sha256_16"] is None
    assert read_build_config(out).controller_sha256_16 is None
    assert "records no controller config digest" in caplog.text
    assert card["code_versions"] == ["unknown", card["code_version"]]
    caplog.clear()
    assert fill_outcomes(out, workers=1)["records"] == 0
    assert "records no controller config digest" in caplog.text


def test_a_release_of_zero_is_refused_by_build_and_reverify(tmp_path):
    from typer.testing import CliRunner

    from eamp.cli import app

    for cmd in (["build", "--out", str(tmp_path / "ds")], ["reverify"]):
        res = CliRunner().invoke(app, ["dataset", *cmd, "--release-after-event-s", "0"])
        assert res.exit_code == 2, res.output
        text = " ".join(res.output.replace("│", " ").split())  # rich boxes and wraps it
        assert "Invalid value for '--release-after-event-s': must be > 0 s" in text
    assert not (tmp_path / "ds").exists()
