"""``eamp train student --kind compact|lora``: distil D_pv into a student (eq. 13).

- ``compact``: ``members`` :class:`services.strategy.student.StudentNet` from scratch (seeds
  ``seed``, ``seed + 1``, ...), each by NLL (cross-entropy) of the verified label with its own
  validation-loss early stop (validation = every 10th train sample by seed; the held-out
  split is never touched), saved as one :class:`~services.strategy.student.StudentEnsemble`
  (one member: a plain net). Writes the checkpoint the strategy service loads by default
  plus a JSON card beside it (``<name>.json``).
- ``lora``: PEFT LoRA (language-model projections only, answer-token loss) on a local
  Qwen3-VL via :func:`shared.vlm.lora.train_lora`; the samples are built with the hf-lora
  backend's own request builder and prompt file, so training and serving prompts match.
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from eamp.distill.dataset import (
    DatasetError,
    content_digest,
    load_card,
    load_records,
    relabel,
    student_samples,
    train_val_split,
    vl_samples,
)
from shared.files import write_json

SHIPPED_NAME = "compact_student"


def extra_rules(given: str | Sequence[str] | None, label_rule: str, n: int) -> list[str]:
    """The label rule of each of ``n`` extra datasets: ``given`` once for all, or one each."""
    if given is None:
        return [label_rule] * n
    if isinstance(given, str):
        return [given] * n
    given = list(given)
    if len(given) == 1:
        return given * n
    if len(given) != n:
        raise ValueError(f"once for all {n} extra datasets or once each, not {len(given)} times")
    return given


def _extra_label_args(label_rule: str, rules: Sequence[str]) -> list[str]:
    """The fewest ``--extra-label`` options that give ``rules`` back (for the card)."""
    if len(set(rules)) > 1:
        return list(rules)
    return [rules[0]] if rules and rules[0] != label_rule else []


def train_compact(
    data: Path,
    out: Path,
    *,
    epochs: int = 200,
    batch_size: int = 32,
    lr: float = 3e-3,
    patience: int = 25,
    seed: int = 0,
    members: int = 1,
    threads: int = 2,
    kind_dropout: float = 0.0,
    progress: Any = None,
    config_overrides: dict[str, Any] | None = None,
    extra_data: Sequence[Path] = (),
    label_rule: str = "verified",
    margin_m: float = 3.0,
    extra_label_rule: str | Sequence[str] | None = None,
) -> dict[str, Any]:
    """Train the compact student on ``data``'s train split (plus the train splits of
    ``extra_data``, e.g. on-policy keyframes); save checkpoint + card to ``out``.

    Validation is every 10th train sample by seed of each dataset. ``label_rule``:
    ``verified`` (the stored label, which held-out SAcc is measured against) or
    ``near-best`` (:func:`eamp.distill.dataset.relabel`, needs outcome tables) for ``data``;
    ``extra_label_rule`` for ``extra_data``: one rule for all, or one per dataset in order
    (default: ``label_rule``), since on-policy sets may have outcome tables where a second
    scripted build has none. The validation samples get the same rules, so early stopping
    follows the training labels.
    ``progress(member, stats)`` is called after every epoch of every member."""
    import torch

    from services.strategy.student import (
        StudentConfig,
        StudentEnsemble,
        evaluate,
        save_checkpoint,
        train_student,
        weights_digest,
    )

    if members < 1:
        raise ValueError(f"members must be >= 1, got {members}")
    roots = [Path(data), *map(Path, extra_data)]
    if len({r.resolve() for r in roots}) != len(roots):
        raise DatasetError(f"a dataset is given twice: {', '.join(map(str, roots))}")
    tr, va, train_s, val_s_list = [], [], [], []
    relabelled = 0
    t0 = time.perf_counter()
    rules = [label_rule, *extra_rules(extra_label_rule, label_rule, len(extra_data))]
    for root, rule in zip(roots, rules, strict=True):
        stored = load_records(root, "train")
        records = relabel(root, stored, rule, margin_m)
        relabelled += sum(a["label"] != b["label"] for a, b in zip(stored, records, strict=True))
        if len(records) < 2:
            raise DatasetError(f"{root}: needs at least 2 train samples, has {len(records)}")
        r_tr, r_va = train_val_split(records)
        if not r_va:
            r_tr, r_va = records, []
        tr += r_tr
        va += r_va
        train_s += student_samples(root, r_tr)
        val_s_list += student_samples(root, r_va)
    val_s = val_s_list or None
    config = StudentConfig(**(config_overrides or {}))
    results = []
    for m in range(members):
        results.append(
            train_student(
                train_s,
                val_samples=val_s,
                config=config,
                epochs=epochs,
                batch_size=batch_size,
                lr=lr,
                patience=patience,
                seed=seed + m,
                threads=threads,
                kind_dropout=kind_dropout,
                progress=(lambda stats, m=m: progress(m, stats)) if progress else None,
            )
        )
    model = StudentEnsemble([r.model for r in results])  # one member is saved as its net
    seconds = time.perf_counter() - t0
    train_loss, train_acc = evaluate(model, train_s)
    val_loss, val_acc = evaluate(model, val_s) if val_s else (None, None)
    n_params = sum(p.numel() for p in model.parameters())
    member_cards = []
    for m, r in enumerate(results):
        best = r.history[r.best_epoch]  # its weights are the ones kept
        member_cards.append(
            {
                "seed": seed + m,
                "epochs_run": len(r.history),
                "best_epoch": r.best_epoch,
                "val_loss": best.val_loss,
                "val_acc": best.val_acc,
                "history": [
                    {
                        "epoch": h.epoch,
                        "train_loss": h.train_loss,
                        "val_loss": h.val_loss,
                        "val_acc": h.val_acc,
                    }
                    for h in r.history
                ],
            }
        )
    digests = [content_digest(r) for r in roots]
    digest = digests[0]
    if extra_data or set(rules) != {"verified"}:  # the name tells the training data apart
        combined = "+".join(f"{d}:{k}" for d, k in zip(digests, rules, strict=True))
        if "near-best" in rules:
            combined += f"|{margin_m}"
        digest = hashlib.sha256(combined.encode()).hexdigest()[:16]
    card = {
        "name": f"{SHIPPED_NAME}:{digest}",
        "kind": "compact",
        "dataset": str(data),
        "dataset_content_sha256_16": digests[0],
        "dataset_card": load_card(data).get("splits", {}).get("train", {}),
        "extra_datasets": [
            {
                "dataset": str(r),
                "content_sha256_16": d,
                "keyframes": load_card(r).get("keyframes", "scripted"),
                "dataset_card": load_card(r).get("splits", {}).get("train", {}),
            }
            for r, d in zip(roots[1:], digests[1:], strict=True)
        ],
        "n_train": len(tr),
        "n_val": len(va),
        "train_labels": dict(sorted(Counter(r["label"] for r in tr).items())),
        "label_rule": label_rule,
        "extra_label_rule": rules[1] if extra_data and len(set(rules[1:])) == 1 else None,
        "extra_label_rules": rules[1:],
        "margin_m": margin_m if "near-best" in rules else None,
        "relabelled": relabelled,
        "config": config.model_dump(mode="json"),
        "params": n_params,
        "weights_sha256_16": weights_digest(model),
        "members": member_cards,
        "final": {
            "train_loss": train_loss,
            "train_acc": train_acc,
            "val_loss": val_loss,
            "val_acc": val_acc,
        },
        "hyper": {
            "epochs": epochs,
            "batch_size": batch_size,
            "lr": lr,
            "patience": patience,
            "seed": seed,
            "members": members,
            "threads": threads,
            "kind_dropout": kind_dropout,
        },
        "torch": torch.__version__,
        "seconds": round(seconds, 1),
        "command": f"eamp train student --kind compact --data {data} "
        + "".join(f"--extra-data {r} " for r in roots[1:])
        + (f"--label {label_rule} " if label_rule != "verified" else "")
        + "".join(f"--extra-label {r} " for r in _extra_label_args(label_rule, rules[1:]))
        + (f"--margin-m {margin_m} " if "near-best" in rules else "")
        + f"--out {out} --seed {seed} --members {members} --epochs {epochs} "
        f"--patience {patience} --kind-dropout {kind_dropout}",
    }
    save_checkpoint(out, model, meta=card)
    write_json(out.with_suffix(".json"), card, indent=2)
    return card


def train_lora_student(
    data: Path,
    model_path: Path,
    out: Path,
    *,
    prompt_path: Path | None = None,
    epochs: int = 3,
    lr: float = 2e-4,
    rank: int = 16,
    alpha: int = 32,
    seed: int = 0,
    threads: int = 2,
    limit: int | None = None,
    progress: bool = True,
    patience: int = 2,
    max_pixels: int | None = None,
    device: str = "auto",
) -> dict[str, Any]:
    """LoRA-distil the train split into ``model_path``; the adapter goes to ``out``."""
    from services.strategy.config import DEFAULT_PROMPT
    from shared.vlm.lora import train_lora

    records = load_records(data, "train")
    tr, va = train_val_split(records)
    if limit is not None:
        tr, va = tr[:limit], va[: max(1, limit // 5)]
    if not tr:
        raise DatasetError(f"{data}: no train samples")
    prompt = prompt_path or DEFAULT_PROMPT
    report = train_lora(
        model_path,
        vl_samples(data, tr, prompt),
        out,
        epochs=epochs,
        lr=lr,
        rank=rank,
        alpha=alpha,
        seed=seed,
        val_samples=vl_samples(data, va, prompt) if va else None,
        patience=patience,
        progress=progress,
        num_threads=threads,
        max_pixels=max_pixels,
        device=device,
    )
    command = (
        f"eamp train student --kind lora --data {data} --model-path {model_path} --out {out} "
        f"--epochs {epochs} --lr {lr} --rank {rank} --alpha {alpha} --seed {seed} "
        f"--patience {patience}"
        + (f" --limit {limit}" if limit is not None else "")
        + (f" --max-pixels {max_pixels}" if max_pixels is not None else "")
    )
    card = {
        "kind": "lora",
        "dataset": str(data),
        "dataset_content_sha256_16": content_digest(data),
        "prompt": str(prompt),
        "command": command,
        **report.to_dict(),
    }
    write_json(Path(out) / "distill_card.json", card, indent=2)
    return card
