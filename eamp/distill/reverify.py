"""``eamp dataset reverify``: the labels a built dataset would get under other verification
settings, from its stored snapshots, against the labels it has (read only).

The verified label depends on how the verifier drives the rollouts (horizon, SMPC solve
rate, safety margins). This re-runs every strategy's rollout for a selection of samples with
the settings given and reports how many labels, teacher verdicts and near-best labels
change, and how: what a rebuild with those settings would change, at a fraction of its cost.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from eamp.distill.build import read_build_config
from eamp.distill.dataset import load_records
from eamp.distill.verify import RolloutResult, VerifyConfig, near_best_label, verified_label


def select(
    records: Sequence[dict[str, Any]],
    split: str | None,
    event: str | None = None,
    limit: int | None = None,
) -> list[dict[str, Any]]:
    """Records of ``split`` (None: all) and ``event`` by split, then seed; the first ``limit``."""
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
    train_label: str = "verified",
) -> dict[str, Any]:
    """Pure: stored labels against the labels of the new outcome tables.

    A sample a rebuild would not keep is counted as ``dropped``, not as a changed label:
    nothing feasible, or (``train_label="teacher"``, train split) the teacher's s* no longer
    feasible."""
    n = same = dropped = teacher_flips = 0
    nb_n = nb_same = 0
    changes: Counter[str] = Counter()
    teacher_changes: Counter[str] = Counter()
    by_event: dict[str, list[int]] = {}
    changed: list[dict[str, Any]] = []
    for r in records:
        new = new_tables[r["id"]]
        teacher = r["teacher_strategy"]
        if train_label == "teacher" and r["split"] == "train":
            label = teacher if new[teacher].feasible else None
        else:
            label = verified_label(teacher, new)[0]
        n += 1
        ok = label == r["label"]
        same += ok
        if label is None:
            dropped += 1
        elif not ok:
            changes[f"{r['label']} -> {label}"] += 1
        if not ok:
            changed.append({"id": r["id"], "event": r["event"], "old": r["label"], "new": label})
        cell = by_event.setdefault(r["event"], [0, 0])
        cell[0] += 1
        cell[1] += ok
        if new[teacher].feasible != bool(r["teacher_feasible"]):
            teacher_flips += 1
            teacher_changes[
                f"{teacher}: {r['verification']['reason']} -> {new[teacher].reason}"
            ] += 1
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
        "changed": changed,  # sample by sample (new None: dropped), to rescore a model
        "dropped": dropped,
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
    changes: dict[str, Any] | None = None,
    *,
    split: str | None = "heldout",
    event: str | None = None,
    limit: int | None = None,
    workers: int = 2,
    margin_m: float = 3.0,
    on_done: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Roll out every strategy of the selected samples under the build's verification
    settings with ``changes`` (validated); compare the labels with the stored ones."""
    from eamp.distill.outcomes import init_worker
    from eamp.distill.pool import fork_pool
    from services.controller.config import loaded_digest

    root = Path(root)
    build = read_build_config(root)
    verify = VerifyConfig.model_validate({**build.verify.model_dump(), **(changes or {})})
    records = load_records(root)
    chosen = select(records, split, event, limit)
    if not chosen:
        events = sorted({r["event"] for r in records})
        raise ValueError(
            f"{root}: no samples for split={split!r}, event={event!r} "
            f"(events in this dataset: {', '.join(events)})"
        )
    verify_json = verify.model_dump_json()
    jobs = [(str(root), r) for r in chosen]
    tables: dict[str, dict[str, RolloutResult]] = {}

    def collect(results: Any) -> None:
        for sid, outcomes in results:
            tables[sid] = {k: RolloutResult(**v) for k, v in outcomes.items()}
            if on_done is not None:
                on_done(len(tables), len(jobs))

    if workers > 1:
        # the context manager terminates the workers on an error or Ctrl-C
        with fork_pool(workers, init_worker, (verify_json,)) as pool:
            collect(pool.imap(_job, jobs, chunksize=2))
    else:
        init_worker(verify_json)
        collect(map(_job, jobs))
    report = compare_labels(chosen, tables, margin_m, build.train_label)
    report.update(
        dataset=str(root),
        split=split or "all",
        event=event,
        train_label=build.train_label,
        stored_verify=build.verify.model_dump(),
        verify=verify.model_dump(),
        # the rollouts here use the installed controller: a label can change with it too
        stored_controller_sha256_16=build.controller_sha256_16,
        controller_sha256_16=loaded_digest(),
    )
    return report
