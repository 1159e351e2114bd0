"""The experiments' bar charts: the bars are the rows, with the spread of the episodes."""

from __future__ import annotations

from pathlib import Path

import pytest

from eamp.experiments import bars
from eamp.experiments.figure import figure
from eamp.experiments.tables import aggregate


def _record(level: str, method: str, ok: bool, ttc: float | None, ftime: float) -> dict:
    return {
        "task_group": level,
        "method": method,
        "success": ok,
        "min_ttc": ttc,
        "ftime": ftime,
        "tlen": 100.0,
        "svar": 1.0,
        "collision": False,
        "timeout": not ok,
        "triggers": 1,
    }


def test_the_bars_are_the_rows_with_their_spread_and_marks() -> None:
    """Heights are the rows' values (SRate in %), the error bar the s.d. of the episodes the
    mean is of, a None value an "n/a" and no bar, a TTC holding capped episodes a "*"."""
    import statistics

    records = [
        _record("easy", "eamp", True, 2.0, 30.0),
        _record("easy", "eamp", True, None, 34.0),
        _record("easy", "eamp", False, 1.0, 90.0),  # not in FTime
        _record("easy", "rda", False, 3.0, 90.0),  # no success: FTime None
    ]
    rows = aggregate(records)
    with figure(9, 3) as fig:  # (cleared on leaving: what it drew is checked inside)
        axes = fig.subplots(1, 3)
        drawn = bars.draw_grouped(axes, rows, "level", ["srate", "ttc", "ftime"], records)
        got = {(b.metric, b.method): b for b in drawn}
        assert got["srate", "eamp"].height == pytest.approx(100 * 2 / 3)
        assert got["ttc", "eamp"].std == pytest.approx(statistics.stdev([2.0, 5.0, 1.0]))
        assert got["ttc", "eamp"].capped == 1 and got["ttc", "rda"].capped == 0
        assert got["ftime", "eamp"].height == 32.0
        assert got["ftime", "eamp"].std == pytest.approx(statistics.stdev([30.0, 34.0]))
        assert got["ftime", "rda"].height is None and got["ftime", "rda"].std is None
        heights = sorted(p.get_height() for p in axes[2].patches)
        assert heights == [32.0]  # no bar for the None
        assert [t.get_text() for t in axes[2].texts] == ["n/a"]
        assert [t.get_text() for t in axes[1].texts] == ["*"]
        assert axes[0].get_title() == "SRate (%) ↑"


def test_the_bar_charts_write_with_and_without_records(tmp_path: Path) -> None:
    records = [_record("easy", "eamp", True, 2.0, 30.0), _record("hard", "ocp", True, 2.5, 31.0)]
    out = bars.plot_exp2(aggregate(records), tmp_path / "exp2.pdf", records, note="exp2 on x")
    assert out.read_bytes().startswith(b"%PDF")
    rows = aggregate(records, by_level=False)
    assert bars.plot_exp3(rows, tmp_path / "exp3.png").read_bytes().startswith(b"\x89PNG")


def test_a_method_without_a_row_at_the_first_level_is_in_the_legend() -> None:
    records = [_record("easy", "eamp", True, 2.0, 30.0), _record("hard", "ocp", True, 2.5, 31.0)]
    with figure(9, 3) as fig:
        axes = fig.subplots(1, 2)
        bars.draw_grouped(axes, aggregate(records), "level", ["srate", "ftime"], records)
        assert sorted(axes[0].get_legend_handles_labels()[1]) == ["EAMP", "OCP"]
