"""``eamp dataset reverify``: the labels a built dataset would get under other verification
settings, from its stored snapshots, against the labels it has (read only).

The verified label depends on how the verifier drives the rollouts (horizon, SMPC solve
rate, safety margins). This re-runs every strategy's rollout for a selection of samples with
the settings given and reports how many labels, teacher verdicts and near-best labels
change, and how: what a rebuild with those settings would change, at a fraction of its cost.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from eamp.distill.build import BUILD_CONFIG, MANIFEST, BuildConfig, read_jsonl
from eamp.distill.verify import RolloutResult, VerifyConfig, near_best_label, verified_label


def _stored_verify(root: Path) -> VerifyConfig:
    cfg_path = root / BUILD_CONFIG
    if not cfg_path.is_file():
        raise ValueError(f"{cfg_path}: missing (not a dataset built by `eamp dataset build`)")
    raw = json.loads(cfg_path.read_text(encoding="utf-8"))
    raw.setdefault("train_label", "teacher")
    return BuildConfig.model_validate(raw).verify


def select(
    records: Sequence[dict[str, Any]],
    split: str | None,
    event: str | None = None,
    limit: int | None = None,
) -> list[dict[str, Any]]:
    """Records of ``split`` (None: all) and ``event``, in seed order, the first ``limit``."""
    chosen = [
        r
        for r in records
        if (split is None or r["split"] == split) and (event is None or r["event"] == event)
    ]
    chosen.sort(key=lambda r: (r["split"], r["seed"]))
    return chosen[:limit] if limit is not None else chosen


def compare_labels(
    records: Sequence[dict[str, Any]],
    new_tables: dict[str, dict[str, RolloutResult]],
    margin_m: float = 3.0,
) -> dict[str, Any]:
    """Pure: stored labels against the labels of the new outcome tables."""
    n = same = teacher_flips = 0
    nb_n = nb_same = 0
    changes: Counter[str] = Counter()
    teacher_changes: Counter[str] = Counter()
    by_event: dict[str, list[int]] = {}
    for r in records:
        new = new_tables[r["id"]]
        teacher = r["teacher_strategy"]
        label, _ = verified_label(teacher, new)
        n += 1
        ok = label == r["label"]
        same += ok
        if not ok:
            changes[f"{r['label']} -> {label}"] += 1
        cell = by_event.setdefault(r["event"], [0, 0])
        cell[0] += 1
        cell[1] += ok
        if new[teacher].feasible != bool(r["teacher_feasible"]):
            teacher_flips += 1
            verdict = "feasible" if new[teacher].feasible else new[teacher].reason
            teacher_changes[f"{teacher}: {r['verification']['reason']} -> {verdict}"] += 1
        if "outcomes" in r:  # the near-best training label needs both tables
            old = {k: RolloutResult(**v) for k, v in r["outcomes"].items()}
            nb_n += 1
            nb_same += (
                near_best_label(teacher, old, margin_m)[0]
                == near_best_label(teacher, new, margin_m)[0]
            )
    return {
        "samples": n,
        "label_same": same,
        "label_agreement": round(same / n, 4) if n else None,
        "label_changes": dict(changes.most_common()),
        "teacher_verdict_flips": teacher_flips,
        "teacher_verdict_changes": dict(teacher_changes.most_common()),
        "near_best_samples": nb_n,
        "near_best_same": nb_same,
        "per_event": {
            ev: {"samples": c[0], "label_same": c[1]} for ev, c in sorted(by_event.items())
        },
        "margin_m": margin_m,
    }


def _job(args: tuple[str, dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    from eamp.distill.outcomes import outcome_table

    root, record = args
    return record["id"], outcome_table(root, record, reuse=False)["outcomes"]


def reverify(
    root: Path,
    verify: VerifyConfig,
    *,
    split: str | None = "heldout",
    event: str | None = None,
    limit: int | None = None,
    workers: int = 2,
    margin_m: float = 3.0,
    on_done: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Roll out every strategy of the selected samples under ``verify``; compare labels."""
    from eamp.distill.outcomes import _init

    root = Path(root)
    stored = _stored_verify(root)
    chosen = select(read_jsonl(root / MANIFEST), split, event, limit)
    if not chosen:
        raise ValueError(f"{root}: no samples for split={split!r}, event={event!r}")
    verify_json = verify.model_dump_json()
    tables: dict[str, dict[str, RolloutResult]] = {}
    jobs = [(str(root), r) for r in chosen]
    pool = None
    if workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("fork").Pool(workers, initializer=_init, initargs=(verify_json,))
        results = pool.imap(_job, jobs, chunksize=2)
    else:
        _init(verify_json)
        results = map(_job, jobs)
    try:
        for sid, outcomes in results:
            tables[sid] = {k: RolloutResult(**v) for k, v in outcomes.items()}
            if on_done is not None:
                on_done(len(tables), len(jobs))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    report = compare_labels(chosen, tables, margin_m)
    report.update(
        dataset=str(root),
        split=split or "all",
        event=event,
        stored_verify=stored.model_dump(),
        verify=verify.model_dump(),
    )
    return report
