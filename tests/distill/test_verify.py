"""Verified labels, best feasible strategy and regret on hand-made outcome tables."""

from __future__ import annotations

import pytest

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


class _Anomaly:
    def __init__(self, onset_s: float | None, end_s: float | None) -> None:
        self.onset_s, self.end_s = onset_s, end_s


def test_a_strategy_is_released_only_after_every_begun_anomaly_ended_and_the_hold():
    from eamp.distill.verify import released

    crossing = _Anomaly(onset_s=2.0, end_s=6.0)
    later = _Anomaly(onset_s=None, end_s=None)  # not begun: does not hold the strategy
    assert not released([crossing, later], 1.0, 20.0, None)  # the built datasets: never
    assert not released([crossing], 1.0, 5.0, 3.0)  # still crossing
    assert not released([crossing], 1.0, 8.9, 3.0)  # ended 2.9 s ago
    assert released([crossing, later], 1.0, 9.0, 3.0)
    assert not released([_Anomaly(2.0, None)], 1.0, 30.0, 3.0)  # never ends: held
    # nothing happening: the decision still runs for the hold after it was taken
    assert not released([], 4.0, 6.5, 3.0)
    assert released([], 4.0, 7.0, 3.0)


def test_a_stop_that_waits_out_a_crossing_verifies_once_released():
    """Held-out jaywalk seed 1000044: held for 8 s, the teacher's ``stop`` stagnates; with the
    deployed hold after the crossing ends, the nominal template drives on and it verifies."""
    from eamp.distill.keyframes import extract_keyframe
    from eamp.distill.outcomes import _W, init_worker
    from eamp.distill.verify import VerifyConfig, rollout

    init_worker(VerifyConfig().model_dump_json())
    kf = extract_keyframe(1_000_044)
    assert kf is not None and kf.event == "jaywalk"
    held = rollout(kf.world, kf.snapshot, _W["mpc"], "stop", VerifyConfig())
    freed = rollout(
        kf.world, kf.snapshot, _W["mpc"], "stop", VerifyConfig(release_after_event_s=3.0)
    )
    assert (held.reason, held.released_s) == ("stagnation", None)
    assert "released_s" not in held.to_json()  # the records of every build so far
    assert freed.feasible and freed.released_s is not None
    assert freed.progress_m > held.progress_m
    (crossing,) = [a for a in kf.world.anomalies if a.kind.value == "jaywalk"]  # freed's world
    assert crossing.end_s is not None
    assert freed.released_s == pytest.approx(crossing.end_s + 3.0 - kf.time_s, abs=0.051)
