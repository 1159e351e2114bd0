"""``eamp dataset reverify``: a tiny real build re-verified from its snapshots."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from eamp.cli import app
from eamp.distill.build import BuildConfig, build_dataset
from eamp.distill.dataset import load_records
from eamp.distill.reverify import reverify
from eamp.distill.verify import VerifyConfig

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    """Train seeds 92 (teacher's `stop` rejected, relabelled) and 93 (verified), 4 s rollouts."""
    out = tmp_path_factory.mktemp("rv") / "ds"
    cfg = BuildConfig(n_train=2, n_heldout=0, train_seed0=92, verify=VerifyConfig(horizon_s=4.0))
    build_dataset(out, cfg, workers=1)
    return out, cfg


def test_as_stored_every_label_and_verdict_is_reproduced(tiny) -> None:
    out, cfg = tiny
    rep = reverify(out, cfg.verify, split="train", workers=1)
    assert rep["samples"] == 2 and rep["label_same"] == 2 and rep["label_changes"] == {}
    assert rep["teacher_verdict_flips"] == 0
    assert rep["near_best_samples"] == 1 and rep["near_best_same"] == 1  # seed 92's table
    assert rep["stored_verify"] == rep["verify"] == cfg.verify.model_dump()


def test_a_larger_margin_flips_the_verdict_it_should(tiny) -> None:
    out, cfg = tiny
    (kept,) = [r for r in load_records(out) if r["teacher_feasible"]]
    clearance = kept["verification"]["min_clearance_m"]
    assert clearance is not None  # so a larger margin must reject it
    margin = round(clearance + 1.0, 1)
    strict = cfg.verify.model_copy(update={"min_clearance_m": margin})
    res = runner.invoke(
        app,
        [
            "dataset",
            "reverify",
            "--data",
            str(out),
            "--split",
            "train",
            "--min-clearance-m",
            str(margin),
            "--workers",
            "1",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["verify"] == strict.model_dump()
    flip = f"{kept['teacher_strategy']}: ok -> low_clearance"
    assert rep["teacher_verdict_changes"].get(flip) == 1
    assert rep["label_same"] + sum(rep["label_changes"].values()) == rep["samples"] == 2


def test_bad_input_is_named(tiny, tmp_path) -> None:
    out, _ = tiny
    res = runner.invoke(app, ["dataset", "reverify", "--data", str(out), "--split", "val"])
    assert res.exit_code == 2 and "--split must be" in res.output
    res = runner.invoke(app, ["dataset", "reverify", "--data", str(tmp_path)])
    assert res.exit_code == 2 and "build_config.json" in res.output
    res = runner.invoke(
        app, ["dataset", "reverify", "--data", str(out), "--split", "train", "--event", "nope"]
    )
    assert res.exit_code == 2 and "no samples" in res.output
