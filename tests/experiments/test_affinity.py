"""Bench workers on CPUs: the plan (pure) and real pinned workers, whose results must be those
of unpinned ones."""

from __future__ import annotations

from pathlib import Path

import pytest

from eamp.experiments.affinity import available_cpus, pin_or_run_free, plan_cpus
from eamp.experiments.bench import plan_exp2, run_experiment
from eamp.experiments.compare import compare_episodes, load_episodes


def test_auto_pins_only_as_many_workers_as_cpus() -> None:
    assert plan_cpus(2, [0, 1]) == [0, 1]
    assert plan_cpus(4, [0, 2, 5, 7]) == [0, 2, 5, 7]
    assert plan_cpus(1, [0, 1]) is None  # one stack may use both CPUs
    assert plan_cpus(1, [3]) is None  # nothing to gain from pinning a lone worker
    assert plan_cpus(2, [0, 1, 2, 3]) is None  # spare CPUs: let the OS use them
    assert plan_cpus(3, [0, 1]) is None  # more stacks than CPUs: the OS balances better
    assert plan_cpus(2, []) is None  # an OS that cannot pin: auto does not try


def test_pin_on_goes_round_robin_and_off_never_pins() -> None:
    assert plan_cpus(3, [4, 6], pin=True) == [4, 6, 4]
    assert plan_cpus(1, [0, 1], pin=True) == [0]
    assert plan_cpus(2, [0, 1], pin=False) is None


def test_a_pin_that_cannot_be_done_says_why() -> None:
    with pytest.raises(ValueError, match="sched_setaffinity"):
        plan_cpus(2, [], pin=True)
    with pytest.raises(ValueError, match="workers must be >= 1"):
        plan_cpus(0, [0, 1])


def test_a_worker_that_cannot_be_pinned_runs_where_it_may_and_says_why() -> None:
    before = available_cpus()
    assert pin_or_run_free(None) == (before, None)
    outside = max(before, default=0) + 4096  # no machine here has this CPU
    cpus, why = pin_or_run_free(outside)
    assert cpus == before == available_cpus()  # the failed pin changed nothing
    assert why is not None and f"not pinned to CPU {outside}" in why and "unpinned" in why


@pytest.mark.timeout(300)
@pytest.mark.slow
def test_pinned_workers_keep_to_their_cpu_and_give_the_unpinned_results(tmp_path: Path) -> None:
    cpus = available_cpus()
    tasks = plan_exp2(2, methods=["rda"], levels=["easy"], time_limit_s=2.0)
    pinned = run_experiment(
        "exp2", tasks, tmp_path / "pinned", 2, "paper", show_progress=False, pin=True
    )
    assert pinned["episodes_run_now"] == 2 and not pinned["errors"] and pinned["pinned"]
    # read back inside each worker after pinning, not the plan echoed
    assert pinned["worker_cpus"] == [[c] for c in plan_cpus(2, cpus, pin=True)]
    free = run_experiment(
        "exp2", tasks, tmp_path / "free", 2, "paper", show_progress=False, pin=False
    )
    assert free["episodes_run_now"] == 2 and not free["errors"] and not free["pinned"]
    assert free["worker_cpus"] == [cpus, cpus]
    rep = compare_episodes(load_episodes(tmp_path / "pinned"), load_episodes(tmp_path / "free"))
    assert (rep["common"], rep["identical"], rep["changed"]) == (2, 2, [])
