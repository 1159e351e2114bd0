"""Verified labels, best feasible strategy and regret on hand-made outcome tables."""

from __future__ import annotations

from eamp.distill.verify import RolloutResult, best_feasible, regrets, verified_label


def res(strategy: str, feasible: bool, score: float) -> RolloutResult:
    return RolloutResult(
        strategy=strategy,
        feasible=feasible,
        reason="ok" if feasible else "collision",
        progress_m=score,
        min_ttc_s=None,
        min_clearance_m=None,
        score=score,
        final_speed_mps=1.0,
        solver_failures=0,
    )


def table() -> dict[str, RolloutResult]:
    return {
        "cruise": res("cruise", False, 30.0),
        "follow": res("follow", True, 12.0),
        "stop": res("stop", True, 8.0),
        "overtake": res("overtake", True, 20.0),
    }


def test_best_feasible_ignores_infeasible_even_with_a_higher_score():
    assert best_feasible(table()) == "overtake"
    assert best_feasible({"cruise": res("cruise", False, 1.0)}) is None


def test_regret_is_relative_to_the_best_feasible():
    r = regrets(table())
    assert r == {"cruise": None, "follow": 8.0, "stop": 12.0, "overtake": 0.0}


def test_verified_label_keeps_a_feasible_teacher_and_replaces_an_infeasible_one():
    assert verified_label("stop", table()) == ("stop", "teacher")
    assert verified_label("cruise", table()) == ("overtake", "best_feasible")
    assert verified_label("cruise", {"cruise": res("cruise", False, 3.0)}) == (None, "none")


def full_table() -> dict[str, RolloutResult]:
    t = table()
    t["yield"] = res("yield", True, 18.5)
    t["nudge"] = res("nudge", False, 25.0)
    return t


def test_near_best_keeps_s_star_only_within_the_margin_of_the_best():
    import pytest

    from eamp.distill.verify import near_best_label

    t = full_table()
    assert near_best_label("overtake", t, 3.0) == ("overtake", "teacher")
    assert near_best_label("yield", t, 3.0) == ("yield", "teacher")  # 1.5 m behind the best
    assert near_best_label("follow", t, 3.0) == ("overtake", "best_feasible")  # 8 m behind
    assert near_best_label("follow", t, 8.0) == ("follow", "teacher")
    assert near_best_label("cruise", t, 100.0) == ("overtake", "best_feasible")  # infeasible
    none = {k: res(k, False, 1.0) for k in t}
    assert near_best_label("stop", none, 3.0) == (None, "none")
    with pytest.raises(ValueError, match="every strategy"):
        near_best_label("stop", table(), 3.0)  # two strategies were not rolled out
