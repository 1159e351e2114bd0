"""Experiment 1 (paper Table II, Fig. 4): SAcc and latency of strategy models on the held-out
split. A prediction counts only if it equals the sample's verified label (see
:func:`eamp.distill.verify.verified_label`). Latency is the median wall time of one decision
(batch 1, CPU, single thread for torch models), measured here and now.

Rows: ``majority`` (most frequent train label), ``teacher:privileged`` (the proposals stored
in the manifest; latency: its rule evaluation), ``compact`` (the student checkpoint through
the same preprocessing as the strategy service), and ``hf-lora`` when a model path is given.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from eamp.distill.dataset import (
    DatasetError,
    ego_of,
    load_records,
    objects_of,
    open_image,
    strategy_input,
)
from shared.messages import STRATEGIES, EventKind

DIFFICULTIES = ("easy", "medium", "hard")


def _acc(pairs: list[tuple[str, str]]) -> float | None:
    return round(sum(p == y for p, y in pairs) / len(pairs), 4) if pairs else None


LABEL_SOURCES = ("teacher", "best_feasible")
EVENTS = (*(k.value for k in EventKind), "none")  # a calm keyframe's event is "none"


UNPARSED = "<unparsed>"  # a VLM's answer that named no strategy: wrong, and counted


def confusion(preds: list[str], labels: list[str]) -> dict[str, dict[str, int]]:
    """label -> prediction -> count, over every strategy (zeros kept: a fixed shape for
    machines) and, when a VLM gave any, its unparsed answers; where the errors go, which SAcc
    alone does not say."""
    names = [s.value for s in STRATEGIES]
    columns = names + ([UNPARSED] if UNPARSED in preds else [])
    out = {y: dict.fromkeys(columns, 0) for y in names}
    for p, y in zip(preds, labels, strict=True):
        out[y][p] += 1
    return out


def _acc_by(
    preds: list[str], records: list[dict[str, Any]], key: str, values: Sequence[str]
) -> dict[str, float | None]:
    """SAcc over the records whose ``key`` has each of ``values`` (None where there are none)."""
    return {
        v: _acc([(p, r["label"]) for p, r in zip(preds, records, strict=True) if r.get(key) == v])
        for v in values
    }


def score_row(
    model: str,
    deployment: str,
    preds: list[str],
    latencies_ms: list[float],
    records: list[dict[str, Any]],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One Table II row; ``per_label_source`` tells apart the labels that are the teacher's
    verified proposal from those that are the best feasible strategy after it failed."""
    labels = [r["label"] for r in records]
    return {
        "model": model,
        "deployment": deployment,
        "latency_ms": round(statistics.median(latencies_ms), 4) if latencies_ms else None,
        "sacc": _acc(list(zip(preds, labels, strict=True))),
        "n": len(records),
        "per_difficulty": _acc_by(preds, records, "difficulty", DIFFICULTIES),
        "per_strategy": _acc_by(preds, records, "label", [s.value for s in STRATEGIES]),
        "per_label_source": _acc_by(preds, records, "label_source", LABEL_SOURCES),
        "per_event": _acc_by(preds, records, "event", EVENTS),
        "confusion": confusion(preds, labels),
        **(extra or {}),
    }


def compact_predictions(
    data: Path,
    records: list[dict[str, Any]],
    checkpoint: Path,
    threads: int = 1,
    with_description: bool = True,
) -> tuple[list[str], list[float], dict[str, str]]:
    """The student's answers, latencies and identity; ``with_description=False`` withholds
    the trigger description (hence the event kind), as a PCS or OCP query, which names no
    kind, would."""
    import torch

    from services.strategy import student as st

    torch.set_num_threads(threads)
    loaded = st.load_checkpoint(checkpoint)
    preds, lat = [], []
    inputs = [
        (
            open_image(data, r["front_image"]),
            ego_of(r),
            objects_of(r),
            r.get("description", "") if with_description else "",
        )
        for r in records
    ]
    img0, ego0, obj0, desc0 = inputs[0]
    for _ in range(3):  # warm-up (allocator, kernels)
        x, e = st.preprocess(img0, ego0, loaded.config, objects=obj0, description=desc0)
        loaded.inference.predict_proba(x[None], e[None])
    for img, ego, objects, description in inputs:
        t0 = time.perf_counter()
        x, e = st.preprocess(img, ego, loaded.config, objects=objects, description=description)
        probs = loaded.inference.predict_proba(x[None], e[None])[0]
        best = st.CLASSES[int(probs.argmax())]
        lat.append((time.perf_counter() - t0) * 1000.0)
        preds.append(best)
    ident = {
        "checkpoint": str(checkpoint),
        "name": str(loaded.meta.get("name", checkpoint.name)),
        "weights_sha256_16": loaded.weights_digest,
    }
    return preds, lat, ident


def hf_predictions(
    data: Path,
    records: list[dict[str, Any]],
    model_path: Path,
    adapter_path: Path | None,
    prompt_path: Path,
    max_new_tokens: int = 8,
    threads: int = 2,
) -> tuple[list[str], list[float], int]:
    import torch

    from services.strategy.backends.hf_lora import vlm_request
    from services.strategy.parsing import AnswerError, parse_strategy_text
    from services.strategy.prompt import StrategyPrompt
    from shared.vlm.qwen import QwenVL

    torch.set_num_threads(threads)
    vlm = QwenVL.load(model_path, adapter_path=adapter_path)
    prompt = StrategyPrompt.load(prompt_path)
    preds, lat, unparsed = [], [], 0
    for r in records:
        images, text, system = vlm_request(prompt, strategy_input(data, r))
        t0 = time.perf_counter()
        raw = vlm.generate(images, text, system=system, max_new_tokens=max_new_tokens)
        lat.append((time.perf_counter() - t0) * 1000.0)
        try:
            preds.append(parse_strategy_text(raw).strategy.value)
        except AnswerError:
            preds.append(UNPARSED)
            unparsed += 1
    return preds, lat, unparsed


def run_exp1(
    data: Path,
    checkpoint: Path | None,
    *,
    hf_model: Path | None = None,
    hf_adapter: Path | None = None,
    prompt_path: Path | None = None,
    limit: int | None = None,
) -> dict[str, Any]:
    from services.strategy.config import DEFAULT_CHECKPOINT, DEFAULT_PROMPT

    held = load_records(data, "heldout")
    train = load_records(data, "train")
    if not held:
        raise DatasetError(f"{data}: no held-out samples")
    if limit is not None:
        held = held[:limit]
    rows = []
    counts = Counter(r["label"] for r in (train or held))
    order = {s.value: i for i, s in enumerate(STRATEGIES)}
    majority = max(counts, key=lambda s: (counts[s], -order[s]))
    rows.append(
        score_row("majority", f"constant '{majority}'", [majority] * len(held), [0.0], held)
    )
    teacher_name = held[0].get("teacher", "privileged")
    rows.append(
        score_row(
            f"teacher:{teacher_name}",
            "privileged ground truth (sim)" if teacher_name == "privileged" else "cloud API",
            [r["teacher_strategy"] for r in held],
            [float(r.get("teacher_latency_ms", 0.0)) for r in held],
            held,
        )
    )
    ckpt = checkpoint or DEFAULT_CHECKPOINT
    preds, lat, ident = compact_predictions(data, held, ckpt)
    rows.append(
        score_row(
            "compact",
            "local CPU, torch 1 thread",
            preds,
            lat,
            held,
            ident,
        )
    )
    # the keyframe description names the ground-truth event kind; in the loop the compact
    # gate names its own guess, and PCS/OCP name none: this row shows what the kind is worth
    preds, lat, ident = compact_predictions(data, held, ckpt, with_description=False)
    rows.append(
        score_row(
            "compact:no-kind",
            "same, description withheld",
            preds,
            lat,
            held,
            ident,
        )
    )
    if hf_model is not None:
        hp, hl, unparsed = hf_predictions(
            data, held, hf_model, hf_adapter, prompt_path or DEFAULT_PROMPT
        )
        label = "hf-lora" if hf_adapter is not None else "hf-base"
        rows.append(
            score_row(
                label,
                f"local CPU, {hf_model.name}",
                hp,
                hl,
                held,
                {"unparsed": unparsed, "adapter": None if hf_adapter is None else str(hf_adapter)},
            )
        )
    return {
        "benchmark": "exp1",
        "dataset": str(data),
        "n_heldout": len(held),
        "label_counts": dict(sorted(Counter(r["label"] for r in held).items())),
        "difficulty_counts": dict(sorted(Counter(r["difficulty"] for r in held).items())),
        "label_sources": dict(sorted(Counter(r["label_source"] for r in held).items())),
        "rows": rows,
    }


def _breakdown(
    rows: list[dict[str, Any]], title: str, field: str, columns: Sequence[str]
) -> list[str]:
    """A titled table of one per-X accuracy field, a row per model ("-": no samples)."""
    fmt = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    lines = ["", title, "", "| model | " + " | ".join(columns) + " |"]
    lines.append("|---|" + "---:|" * len(columns))
    for r in rows:
        cells = [fmt(r.get(field, {}).get(c)) for c in columns]
        lines.append(f"| {r['model']} | " + " | ".join(cells) + " |")
    return lines


def markdown_table(result: dict[str, Any]) -> str:
    lines = [
        f"Experiment 1 on {result['n_heldout']} held-out samples of `{result['dataset']}` "
        f"(labels {result['label_counts']}; label sources {result['label_sources']})",
        "",
        "| model | deployment | latency_ms (median) | SAcc (%) |",
        "|---|---|---:|---:|",
    ]
    for r in result["rows"]:
        lat = "-" if r["latency_ms"] is None else f"{r['latency_ms']:.3f}"
        lines.append(f"| {r['model']} | {r['deployment']} | {lat} | {100 * r['sacc']:.1f} |")
    names = [s.value for s in STRATEGIES]
    sources = (
        "Per label source (SAcc %; teacher: its proposal verified; best_feasible: the best "
        "feasible strategy after it failed)"
    )
    for title, field, columns in (
        (
            f"Per difficulty (SAcc %, n = {result['difficulty_counts']})",
            "per_difficulty",
            DIFFICULTIES,
        ),
        ("Per verified strategy (SAcc %, recall per label)", "per_strategy", names),
        (sources, "per_label_source", LABEL_SOURCES),
        ("Per event of the keyframe (SAcc %)", "per_event", EVENTS),
    ):
        lines += _breakdown(result["rows"], title, field, columns)
    for r in result["rows"]:
        if r["model"].startswith("compact") and "confusion" in r:
            lines += _confusion_table(r)
    return "\n".join(lines) + "\n"


def _confusion_table(row: dict[str, Any]) -> list[str]:
    names = [s.value for s in STRATEGIES]
    lines = ["", f"Confusion of `{row['model']}` (rows: verified label; columns: answer)", ""]
    lines.append("| label | " + " | ".join(names) + " |")
    lines.append("|---|" + "---:|" * len(names))
    for y in names:
        cells = [str(row["confusion"][y][p]) for p in names]
        lines.append(f"| {y} | " + " | ".join(cells) + " |")
    return lines


def plot_fig4(result: dict[str, Any], out_dir: Path) -> list[Path]:
    """The two panels of Fig. 4: SAcc per difficulty (left) and per strategy (right). A
    category without held-out samples is marked n/a, not drawn as 0 %."""

    from eamp.experiments.figure import figure, save_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    rows = result["rows"]
    paths = []
    for key, cats, fname, title in (
        (
            "per_difficulty",
            list(DIFFICULTIES),
            "exp1_difficulty.png",
            "SAcc per scenario difficulty",
        ),
        (
            "per_strategy",
            [s.value for s in STRATEGIES],
            "exp1_strategy.png",
            "SAcc per verified strategy",
        ),
    ):
        with figure(6.4, 3.6, layout="constrained") as fig:
            ax = fig.add_subplot()
            draw_sacc_bars(ax, rows, key, cats)
            ax.set_title(title)
            paths.append(save_figure(fig, out_dir / fname, dpi=120))
    return paths


def draw_sacc_bars(ax: Any, rows: list[dict[str, Any]], key: str, cats: list[str]) -> list[str]:
    """SAcc (%) of each model per category of ``key``; returns the categories marked n/a
    (some model had no held-out sample there), in drawing order."""
    import numpy as np

    x = np.arange(len(cats))
    w = 0.8 / max(len(rows), 1)
    missing = []
    for i, r in enumerate(rows):
        at = x + (i - (len(rows) - 1) / 2) * w
        vals = [r[key][c] for c in cats]
        ax.bar(at, [100 * (v or 0.0) for v in vals], w, label=r["model"])
        for xi, c, v in zip(at, cats, vals, strict=True):
            if v is None:
                ax.text(xi, 2, "n/a", ha="center", va="bottom", rotation=90, fontsize=6)
                missing.append(c)
    ax.set_xticks(x, cats)
    ax.set_ylim(0, 105)
    ax.set_ylabel("SAcc (%) ↑")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(axis="y", alpha=0.3)
    return missing
