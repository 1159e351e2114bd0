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
    hist = card["members"][0]["history"]
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    # 3 balanced classes: chance is 1/3
    assert card["final"]["train_acc"] > 0.6
    assert card["n_val"] > 0 and card["final"]["val_loss"] is not None
    loaded = load_checkpoint(out)
    assert loaded.meta["name"] == card["name"]
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["members"] == card["members"] and side["params"] > 0
    assert out.stat().st_size < 5_000_000


def test_compact_training_is_seeded(synthetic_dataset, tmp_path):
    """Two trainings differ only in their card (``--out``, wall time): the weights digest,
    which a rebuild is checked by, is the same, and the loaded file gives it back."""
    from services.strategy.student import load_checkpoint

    a = train_compact(synthetic_dataset, tmp_path / "a.pt", epochs=2, seed=3, threads=1)
    b = train_compact(synthetic_dataset, tmp_path / "b.pt", epochs=2, seed=3, threads=1)
    assert a["members"] == b["members"]
    assert a["weights_sha256_16"] == b["weights_sha256_16"]
    assert load_checkpoint(tmp_path / "b.pt").weights_digest == a["weights_sha256_16"]
    c = train_compact(synthetic_dataset, tmp_path / "c.pt", epochs=2, seed=4, threads=1)
    assert c["weights_sha256_16"] != a["weights_sha256_16"]


def test_members_are_trained_from_successive_seeds_and_saved_as_one_ensemble(
    synthetic_dataset, tmp_path
):
    from services.strategy.student import StudentEnsemble, load_checkpoint

    one = train_compact(synthetic_dataset, tmp_path / "one.pt", epochs=2, seed=4, threads=1)
    out = tmp_path / "two.pt"
    two = train_compact(synthetic_dataset, out, epochs=2, seed=3, members=2, threads=1)
    assert [m["seed"] for m in two["members"]] == [3, 4]
    assert two["members"][1]["history"] == one["members"][0]["history"]
    loaded = load_checkpoint(out)
    assert isinstance(loaded.model, StudentEnsemble) and len(loaded.model.members) == 2
    assert "--members 2" in two["command"]


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="no manifest"):
        train_compact(tmp_path / "nothing", tmp_path / "x.pt")


def test_rebuild_command_writes_a_checkpoint_the_compact_backend_serves(
    synthetic_dataset, tmp_path
):
    """The documented rebuild command (`eamp train student --kind compact ...`), end to end."""
    from typer.testing import CliRunner

    from eamp.cli import app
    from eamp.distill.dataset import strategy_input
    from services.strategy.backends.base import BackendContext
    from services.strategy.backends.compact import CompactBackend
    from services.strategy.config import StrategySettings

    out = tmp_path / "compact_student.pt"
    res = CliRunner().invoke(
        app,
        [
            "train", "student", "--kind", "compact", "--data", str(synthetic_dataset),
            "--out", str(out), "--epochs", "3", "--threads", "1", "--members", "2",
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert out.is_file() and out.with_suffix(".json").is_file()
    backend = CompactBackend(
        BackendContext(settings=StrategySettings(checkpoint_path=out, bus=False))
    )
    try:
        backend.load_sync()
        rec = json.loads((synthetic_dataset / "manifest.jsonl").read_text().splitlines()[0])
        answer = backend.decide_sync(strategy_input(synthetic_dataset, rec))
        assert answer.probabilities is not None
        assert abs(sum(answer.probabilities.values()) - 1.0) < 1e-4
    finally:
        backend._pool.shutdown(wait=False)


def test_lora_options_are_refused_for_a_compact_student(synthetic_dataset, tmp_path):
    from typer.testing import CliRunner

    from eamp.cli import app

    args = ["train", "student", "--kind", "compact", "--data", str(synthetic_dataset)]
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "s.pt"), "--rank", "4"])
    assert res.exit_code == 2 and "--rank: for --kind lora only" in res.output
    assert not (tmp_path / "s.pt").exists()


def test_compact_options_are_refused_for_a_lora_student(synthetic_dataset, tiny_qwen_dir):
    """Accepted and then not used, they would look like part of the run."""
    from typer.testing import CliRunner

    from eamp.cli import app

    args = ["train", "student", "--kind", "lora", "--data", str(synthetic_dataset)]
    args += ["--model-path", str(tiny_qwen_dir)]
    for extra, name in (
        (["--members", "3"], "--members"),
        (["--kind-dropout", "0.2"], "--kind-dropout"),
        (["--label", "near-best"], "--label"),
    ):
        res = CliRunner().invoke(app, [*args, *extra])
        assert res.exit_code == 2 and f"{name}: for --kind compact only" in res.output
    res = CliRunner().invoke(app, [*args, "--device", "gpu0"])
    assert res.exit_code == 2 and "--device 'gpu0'" in res.output


def test_lora_without_model_path_is_refused(synthetic_dataset):
    from typer.testing import CliRunner

    from eamp.cli import app

    res = CliRunner().invoke(
        app, ["train", "student", "--kind", "lora", "--data", str(synthetic_dataset)]
    )
    assert res.exit_code == 2
    assert "--model-path" in res.output


def test_extra_datasets_add_their_train_splits(synthetic_dataset, tmp_path):
    from tests.distill.conftest import _write_dataset

    extra = _write_dataset(tmp_path / "onpolicy", 20, 4, seed=1)
    base = train_compact(synthetic_dataset, tmp_path / "a.pt", epochs=1, seed=0, threads=1)
    both = train_compact(
        synthetic_dataset, tmp_path / "b.pt", epochs=1, seed=0, threads=1, extra_data=[extra]
    )
    assert both["n_train"] + both["n_val"] == base["n_train"] + base["n_val"] + 20
    assert both["n_val"] == base["n_val"] + 2  # every 10th of each dataset
    assert both["name"] != base["name"]  # the checkpoint names both datasets' digest
    assert [d["dataset"] for d in both["extra_datasets"]] == [str(extra)]
    assert f"--extra-data {extra}" in both["command"]
    with pytest.raises(DatasetError, match="twice"):
        train_compact(synthetic_dataset, tmp_path / "c.pt", extra_data=[synthetic_dataset])
    # the extra label rule applies to the extra datasets only: only those need outcome tables
    with pytest.raises(DatasetError, match=r"onpolicy/manifest\.jsonl"):
        train_compact(
            synthetic_dataset,
            tmp_path / "d.pt",
            epochs=1,
            extra_data=[extra],
            extra_label_rule="near-best",
        )
    # one rule per extra dataset, in order: only the second one needs outcome tables here
    second = _write_dataset(tmp_path / "second", 20, 4, seed=2)
    with pytest.raises(DatasetError, match=r"second/manifest\.jsonl"):
        train_compact(
            synthetic_dataset,
            tmp_path / "e.pt",
            epochs=1,
            extra_data=[extra, second],
            extra_label_rule=["verified", "near-best"],
        )
    three = train_compact(
        synthetic_dataset,
        tmp_path / "f.pt",
        epochs=1,
        threads=1,
        extra_data=[extra, second],
        extra_label_rule=["verified", "verified"],
    )
    assert three["extra_label_rules"] == ["verified", "verified"]
    assert three["n_train"] + three["n_val"] == base["n_train"] + base["n_val"] + 40


def test_extra_label_rules_are_one_for_all_or_one_each():
    from eamp.distill.train import extra_rules

    assert extra_rules(None, "verified", 2) == ["verified", "verified"]
    assert extra_rules("near-best", "verified", 2) == ["near-best", "near-best"]
    assert extra_rules(["near-best"], "verified", 3) == ["near-best"] * 3
    assert extra_rules(["verified", "near-best"], "verified", 2) == ["verified", "near-best"]
    with pytest.raises(ValueError, match="once each, not 2 times"):
        extra_rules(["verified", "near-best"], "verified", 3)


def test_near_best_labels_replace_a_feasible_but_distant_teacher(synthetic_dataset, tmp_path):
    from eamp.distill.dataset import load_records, relabel

    recs = load_records(synthetic_dataset, "train")
    with pytest.raises(DatasetError, match="eamp dataset outcomes"):
        relabel(synthetic_dataset, recs, "near-best")
    with pytest.raises(DatasetError, match="unknown label rule"):
        relabel(synthetic_dataset, recs, "best")
    assert relabel(synthetic_dataset, recs, "verified") is recs

    def outcome(strategy: str, feasible: bool, score: float) -> dict:
        return {
            "strategy": strategy,
            "feasible": feasible,
            "reason": "ok" if feasible else "collision",
            "progress_m": score,
            "min_ttc_s": None,
            "min_clearance_m": None,
            "score": score,
            "final_speed_mps": 1.0,
            "solver_failures": 0,
            "detail": "",
        }

    scores = {"cruise": 10.0, "follow": 6.0, "yield": 4.0, "nudge": 9.0, "overtake": 11.0}
    for r in recs:
        r["outcomes"] = {s: outcome(s, True, v) for s, v in scores.items()}
        r["outcomes"]["stop"] = outcome("stop", True, 0.0)
    out = relabel(synthetic_dataset, recs, "near-best", margin_m=3.0)
    for before, after in zip(recs, out, strict=True):
        if scores.get(before["teacher_strategy"], 0.0) >= 8.0:
            assert after["label"] == before["teacher_strategy"]
        else:
            assert (after["label"], after["label_source"]) == ("overtake", "best_feasible")
    assert any(a["label"] != b["label"] for a, b in zip(recs, out, strict=True))


def test_two_builds_of_the_same_data_give_the_student_the_same_name(synthetic_dataset, tmp_path):
    """The name carries the data's digest without wall times: a rebuild changes only those."""
    import shutil

    from eamp.distill.build import MANIFEST
    from eamp.distill.dataset import content_digest
    from shared.files import file_digest

    rebuilt = tmp_path / "rebuilt"
    shutil.copytree(synthetic_dataset, rebuilt)
    recs = [json.loads(x) for x in (rebuilt / MANIFEST).read_text().splitlines()]
    for k, r in enumerate(recs):
        r["seconds"], r["teacher_latency_ms"] = 1.0 + k, 0.5 + k
    (rebuilt / MANIFEST).write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert file_digest(rebuilt / MANIFEST) != file_digest(synthetic_dataset / MANIFEST)
    assert content_digest(rebuilt) == content_digest(synthetic_dataset)
    a = train_compact(synthetic_dataset, tmp_path / "a.pt", epochs=1, seed=0, threads=1)
    b = train_compact(rebuilt, tmp_path / "b.pt", epochs=1, seed=0, threads=1)
    assert a["name"] == b["name"] and a["members"] == b["members"]
    recs[0]["label"] = "stop" if recs[0]["label"] != "stop" else "cruise"  # the data changes
    (rebuilt / MANIFEST).write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert content_digest(rebuilt) != content_digest(synthetic_dataset)


def test_extra_label_count_must_match_the_extra_datasets(synthetic_dataset):
    from typer.testing import CliRunner

    from eamp.cli import app

    args = ["train", "student", "--kind", "compact", "--data", str(synthetic_dataset)]
    args += ["--extra-data", "a", "--extra-data", "b"]
    args += ["--extra-label", "verified"] * 3
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2
    assert "--extra-label: once for all 2 extra datasets or once each, not 3 times" in res.output


@pytest.mark.parametrize(
    ("args", "setting"),
    [
        (["train", "student", "--kind", "compact"], "EAMP_STRATEGY_CHECKPOINT_PATH"),
        (["train", "gate", "--epochs", "1"], "EAMP_TRIGGER_CHECKPOINT"),
    ],
)
def test_an_installed_package_does_not_train_over_its_shipped_checkpoint(
    synthetic_dataset, tmp_path, monkeypatch, args, setting
):
    """Without --out, a package install is refused before any work: the default would
    overwrite a file inside site-packages."""
    from typer.testing import CliRunner

    import shared.checkout
    from eamp.cli import app
    from services.strategy.config import DEFAULT_CHECKPOINT as STUDENT
    from services.trigger.settings import DEFAULT_CHECKPOINT as GATE

    shipped = STUDENT if args[1] == "student" else GATE
    before = shipped.read_bytes()
    monkeypatch.setattr(shared.checkout, "ROOT", tmp_path / "site-packages")
    if args[1] == "student":
        args = [*args, "--data", str(synthetic_dataset), "--epochs", "1"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    message = " ".join(res.output.split())
    assert "--out is required" in message and f"{setting}=FILE" in message
    assert shipped.read_bytes() == before
