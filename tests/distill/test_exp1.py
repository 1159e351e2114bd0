"""Experiment 1 on a tiny dataset: rows, Markdown table and the two Fig. 4 PNGs."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from eamp.distill.exp1 import markdown_table, plot_fig4, run_exp1
from eamp.distill.train import train_compact


def test_exp1_rows_table_and_plots(synthetic_dataset, tmp_path):
    ckpt = tmp_path / "student.pt"
    train_compact(synthetic_dataset, ckpt, epochs=3, seed=0, threads=1)
    result = run_exp1(synthetic_dataset, ckpt)
    rows = {r["model"]: r for r in result["rows"]}
    assert set(rows) == {"majority", "teacher:privileged", "compact", "compact:no-kind"}
    for r in rows.values():
        assert {"model", "deployment", "latency_ms", "sacc"} <= set(r)
        assert 0.0 <= r["sacc"] <= 1.0
        assert set(r["per_difficulty"]) == {"easy", "medium", "hard"}
    # the synthetic teacher says "cruise" on every 4th sample: 3 of 12 wrong unless the label
    # is cruise (k % 3 == 1 for those k = 0, 4, 8 -> one of them is a cruise sample)
    assert rows["teacher:privileged"]["sacc"] == round(10 / 12, 4)
    # balanced 3 classes: the majority baseline gets one class right
    assert rows["majority"]["sacc"] == round(4 / 12, 4)
    assert rows["compact"]["latency_ms"] > 0
    md = markdown_table(result)
    assert "| compact |" in md and "SAcc" in md
    paths = plot_fig4(result, tmp_path / "fig")
    assert [p.name for p in paths] == ["exp1_difficulty.png", "exp1_strategy.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_exp1_cli_json(synthetic_dataset, tmp_path):
    from eamp.cli import app

    ckpt = tmp_path / "student.pt"
    train_compact(synthetic_dataset, ckpt, epochs=2, seed=0, threads=1)
    res = CliRunner().invoke(
        app,
        ["bench", "exp1", "--data", str(synthetic_dataset), "--checkpoint", str(ckpt), "--json"],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert [r["model"] for r in out["rows"]] == [
        "majority",
        "teacher:privileged",
        "compact",
        "compact:no-kind",
    ]
    assert (synthetic_dataset / "exp1" / "exp1.md").is_file()
    # --out names the folder, as for the other commands (--out-dir is kept)
    for flag in ("--out", "--out-dir"):
        where = tmp_path / flag.strip("-")
        args = ["bench", "exp1", "--data", str(synthetic_dataset), "--checkpoint", str(ckpt)]
        res = CliRunner().invoke(app, [*args, "--limit", "4", flag, str(where)])
        assert res.exit_code == 0, res.output
        assert (where / "exp1.md").is_file() and (where / "exp1_strategy.png").is_file()


def test_rows_tell_teacher_labels_from_best_feasible_ones():
    from eamp.distill.exp1 import score_row

    recs = [
        {"label": "yield", "difficulty": "hard", "label_source": "teacher", "event": "jaywalk"},
        {"label": "cruise", "difficulty": "easy", "label_source": "teacher", "event": "none"},
        {
            "label": "overtake",
            "difficulty": "medium",
            "label_source": "best_feasible",
            "event": "static_obstacle",
        },
        {"label": "cruise", "difficulty": "medium", "label_source": "best_feasible"},
    ]
    row = score_row("m", "d", ["yield", "cruise", "stop", "cruise"], [1.0], recs)
    assert row["sacc"] == 0.75
    assert row["per_label_source"] == {"teacher": 1.0, "best_feasible": 0.5}
    assert row["per_difficulty"] == {"easy": 1.0, "medium": 0.5, "hard": 1.0}
    assert row["per_strategy"]["overtake"] == 0.0 and row["per_strategy"]["nudge"] is None
    assert row["confusion"]["overtake"]["stop"] == 1 and row["confusion"]["cruise"]["cruise"] == 2
    assert sum(sum(c.values()) for c in row["confusion"].values()) == 4
    assert row["per_event"]["jaywalk"] == 1.0 and row["per_event"]["static_obstacle"] == 0.0
    assert row["per_event"]["none"] == 1.0 and row["per_event"]["cut_in"] is None
    md = markdown_table({"n_heldout": 4, "dataset": "x", "label_counts": {}, "label_sources": {},
                         "difficulty_counts": {}, "rows": [row]})  # fmt: skip
    assert "| m | 100.0 | 50.0 |" in md
    assert "Confusion" not in md  # only the compact rows get one
    compact = {**row, "model": "compact"}
    md = markdown_table({"n_heldout": 4, "dataset": "x", "label_counts": {}, "label_sources": {},
                         "difficulty_counts": {}, "rows": [compact]})  # fmt: skip
    assert "| overtake | 0 | 0 | 0 | 0 | 0 | 1 |" in md  # one overtake answered stop


def test_fig4_marks_a_category_without_samples_instead_of_drawing_zero(tmp_path) -> None:
    """No held-out sample of a strategy is no measurement: n/a on the figure, not a 0 % bar."""
    from eamp.distill.exp1 import DIFFICULTIES
    from services.strategy.strategies import STRATEGIES

    per_strategy = {s.value: 0.9 for s in STRATEGIES} | {"stop": None}
    row = {"model": "m", "per_difficulty": dict.fromkeys(DIFFICULTIES, 0.95)}
    row["per_strategy"] = per_strategy
    from eamp.distill.exp1 import draw_sacc_bars
    from eamp.experiments.figure import figure

    with figure(4, 3) as fig:
        ax = fig.add_subplot()
        assert draw_sacc_bars(ax, [row], "per_strategy", list(per_strategy)) == ["stop"]
        assert [t.get_text() for t in ax.texts] == ["n/a"]
    paths = plot_fig4({"rows": [row]}, tmp_path)
    assert [p.name for p in paths] == ["exp1_difficulty.png", "exp1_strategy.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)
    import matplotlib.pyplot as plt

    assert plt.get_fignums() == []  # nothing left open in pyplot either
