"""``eamp dataset outcomes``: roll out every strategy for samples of a built dataset that lack
the outcome table, from their stored snapshots (what ``--all-strategies`` does at build time).

The table gives each sample's best feasible strategy and each strategy's regret, which the
``near-best`` training label needs (:func:`eamp.distill.verify.near_best_label`). Rollouts use
the build's own verification settings (``build_config.json``), so a table filled in later
equals the one the build would have stored. The manifest is rewritten atomically after every
batch, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import gzip
import json
import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

from eamp.distill.build import (
    MANIFEST,
    check_controller,
    dataset_lock,
    read_build_config,
    read_jsonl,
)
from shared.files import write_atomic

_W: dict[str, Any] = {}


def init_worker(verify_json: str) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from eamp.distill.verify import VerifyConfig
    from services.controller.smpc import SemanticMPC

    mpc = SemanticMPC()
    mpc.time_budget_ms = None  # as at build time: results must not depend on the load
    _W["mpc"] = mpc
    _W["verify"] = VerifyConfig.model_validate_json(verify_json)


def outcome_table(root: str, record: dict[str, Any], reuse: bool = True) -> dict[str, Any]:
    """The outcome fields of one record: every strategy rolled out from its snapshot (with
    ``reuse``, the teacher's stored verification stands in for its strategy's rollout)."""
    from eamp.distill.verify import RolloutResult, best_feasible, regrets, rollout
    from services.world import World
    from shared.messages import STRATEGIES

    path = Path(root) / record["snapshot"]
    try:
        with gzip.open(path, "rb") as fh:
            snapshot = pickle.load(fh)
    except (OSError, EOFError, pickle.UnpicklingError) as exc:
        raise ValueError(f"{path}: cannot read the snapshot of {record['id']} ({exc})") from None
    world = World.from_scenario(record["scenario"], record["seed"])
    known = {record["teacher_strategy"]: RolloutResult(**record["verification"])} if reuse else {}
    results = {
        s.value: known.get(s.value) or rollout(world, snapshot, _W["mpc"], s, _W["verify"])
        for s in STRATEGIES
    }
    return {
        "outcomes": {k: r.to_json() for k, r in results.items()},
        "best_feasible": best_feasible(results),
        "regret": regrets(results),
    }


def _job(args: tuple[str, dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    root, record = args
    return record["id"], outcome_table(root, record)


def fill_outcomes(
    root: Path,
    *,
    split: str | None = "train",
    workers: int = 2,
    batch: int = 100,
    on_batch: Callable[[int, int], None] | None = None,
) -> dict[str, int]:
    """Add the outcome table to every record of ``split`` (None: all) that lacks one.

    Holds the dataset's writer lock, so it cannot run beside a build of the same directory.
    The dataset card is not rewritten: its counts do not change."""
    root = Path(root)
    with dataset_lock(root, create=False):
        return _fill_locked(root, split, workers, batch, on_batch)


def _fill_locked(
    root: Path,
    split: str | None,
    workers: int,
    batch: int,
    on_batch: Callable[[int, int], None] | None,
) -> dict[str, int]:
    cfg = read_build_config(root)
    check_controller(cfg, root)
    verify_json = cfg.verify.model_dump_json()
    records = read_jsonl(root / MANIFEST)
    chosen = [r for r in records if split is None or r["split"] == split]
    todo = [r for r in chosen if "outcomes" not in r]
    total = len(todo)
    done = 0
    if on_batch is not None:
        on_batch(done, total)
    pool = None
    if workers > 1 and total:
        from eamp.distill.pool import fork_pool

        pool = fork_pool(workers, init_worker, (verify_json,))
    else:
        init_worker(verify_json)
    try:
        by_id = {r["id"]: r for r in records}
        for i in range(0, total, batch):
            chunk = [(str(root), r) for r in todo[i : i + batch]]
            results = pool.map(_job, chunk, chunksize=4) if pool else [_job(a) for a in chunk]
            for sid, fields in results:
                by_id[sid].update(fields)
            _write_manifest(root, records)
            done += len(chunk)
            if on_batch is not None:
                on_batch(done, total)
    except BaseException:  # Ctrl-C or an error: stop the workers now, not after the batch
        if pool is not None:
            pool.terminate()
            pool.join()
            pool = None
        raise
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return {"filled": done, "already": len(chosen) - total, "records": len(records)}


def _write_manifest(root: Path, records: list[dict[str, Any]]) -> None:
    write_atomic(root / MANIFEST, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
