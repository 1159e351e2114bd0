"""``eamp dataset reverify``: a tiny real build re-verified from its snapshots."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from eamp.cli import app
from eamp.distill.build import BuildConfig, build_dataset
from eamp.distill.dataset import load_records
from eamp.distill.reverify import compare_labels, reverify, select
from eamp.distill.verify import RolloutResult, VerifyConfig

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
    rep = reverify(out, split="train", workers=1)
    assert rep["samples"] == 2 and rep["label_same"] == 2 and rep["label_changes"] == {}
    assert rep["teacher_verdict_flips"] == 0
    assert rep["near_best_samples"] == 1 and rep["near_best_same"] == 1  # seed 92's table
    assert rep["stored_verify"] == rep["verify"] == cfg.verify.model_dump()
    assert rep["stored_controller_sha256_16"] == rep["controller_sha256_16"] is not None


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
    # its teacher label is no longer feasible: it changes or a rebuild would drop it
    teacher = kept["teacher_strategy"]
    assert rep["label_same"] <= 1
    assert rep["dropped"] >= 1 or any(k.startswith(f"{teacher} -> ") for k in rep["label_changes"])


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


def _table(feasible: dict[str, float | None]) -> dict[str, RolloutResult]:
    """Rollouts with a score, or None for infeasible (low TTC)."""
    return {
        s: RolloutResult(
            strategy=s,
            feasible=score is not None,
            reason="ok" if score is not None else "low_ttc",
            progress_m=score or 0.0,
            min_ttc_s=None,
            min_clearance_m=None,
            score=score or 0.0,
            final_speed_mps=0.0,
            solver_failures=0,
        )
        for s, score in feasible.items()
    }


def _rec(rid: str, split: str, teacher: str, label: str, feasible: bool) -> dict:
    reason = "ok" if feasible else "low_ttc"
    return {
        "id": rid,
        "split": split,
        "seed": int(rid[1:]),
        "event": "slow_traffic",
        "teacher_strategy": teacher,
        "label": label,
        "teacher_feasible": feasible,
        "verification": {"reason": reason},
    }


def test_compare_labels_counts_changes_flips_and_drops() -> None:
    six = ("cruise", "follow", "yield", "nudge", "overtake", "stop")
    overtake_ok = _table({s: (20.0 if s == "overtake" else 5.0) for s in six})
    nothing_ok = _table({s: None for s in six})
    records = [
        _rec("h1", "heldout", "overtake", "cruise", False),  # overtake now verifies
        _rec("h2", "heldout", "cruise", "cruise", True),  # nothing verifies now: dropped
        _rec("t3", "train", "cruise", "cruise", True),  # cruise still verifies
    ]
    tables = {"h1": overtake_ok, "h2": nothing_ok, "t3": overtake_ok}
    rep = compare_labels(records, tables)
    assert rep["samples"] == 3 and rep["label_same"] == 1
    assert rep["label_changes"] == {"cruise -> overtake": 1} and rep["dropped"] == 1
    assert rep["teacher_verdict_changes"] == {
        "overtake: low_ttc -> ok": 1,
        "cruise: ok -> low_ttc": 1,
    }
    assert rep["per_event"] == {"slow_traffic": {"samples": 3, "label_same": 1}}
    assert rep["changed"] == [
        {"id": "h1", "event": "slow_traffic", "old": "cruise", "new": "overtake"},
        {"id": "h2", "event": "slow_traffic", "old": "cruise", "new": None},
    ]
    # a strict (teacher-label) build would drop a train sample whose s* fails, not relabel it
    strict = compare_labels(
        [_rec("t4", "train", "follow", "follow", True)],
        {"t4": _table({s: (None if s == "follow" else 9.0) for s in six})},
        train_label="teacher",
    )
    assert strict["dropped"] == 1 and strict["label_changes"] == {}


def test_select_filters_and_orders_by_split_then_seed() -> None:
    recs = [_rec(f"x{i}", sp, "cruise", "cruise", True) for i, sp in ((5, "train"), (2, "train"))]
    recs.append(_rec("x1", "heldout", "cruise", "cruise", True))
    assert [r["id"] for r in select(recs, None)] == ["x1", "x2", "x5"]
    assert [r["id"] for r in select(recs, "train", limit=1)] == ["x2"]
    assert select(recs, "train", event="jaywalk") == []
