"""CLI commands of the distillation pipeline: ``eamp dataset build``, ``eamp train student``,
``eamp bench exp1``. Heavy libraries are imported inside the commands."""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path
from typing import Any

import typer

from shared.cli import fail
from shared.files import write_atomic, write_json

DEFAULT_DATA = Path("data/distill")


def _positive_or_unset(value: float | None) -> float | None:
    """``--release-after-event-s``: unset (hold s for the whole rollout) or > 0 s; one check
    for ``dataset build`` and ``dataset reverify``."""
    if value is not None and value <= 0:
        raise typer.BadParameter("must be > 0 s; leave it out to hold s for the whole rollout")
    return value


def dataset_build(
    out: Path = typer.Option(DEFAULT_DATA, "--out", help="output directory"),
    teacher: str = typer.Option(
        "privileged",
        "--teacher",
        help="privileged (ground-truth rules) or cloud (strategy "
        "service teacher backend; EAMP_STRATEGY_TEACHER__* settings)",
    ),
    all_strategies: bool = typer.Option(
        False, "--all-strategies", help="roll out every strategy and store the outcome table"
    ),
    train_label: str = typer.Option(
        "verified",
        "--train-label",
        help="verified: s* if feasible, else the best feasible strategy (the held-out rule); "
        "teacher: keep s* only if feasible (strict Algorithm 2)",
    ),
    workers: int = typer.Option(2, "--workers", min=1, help="worker processes"),
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted build"),
    n_train: int = typer.Option(2000, "--n-train", min=0, help="train samples"),
    n_heldout: int = typer.Option(200, "--n-heldout", min=0, help="held-out samples"),
    horizon_s: float = typer.Option(8.0, "--horizon-s", min=0.5, help="verification horizon"),
    control_every: int = typer.Option(
        1,
        "--control-every",
        min=1,
        max=10,
        help="verification: world ticks per SMPC solve (1 = the deployed 20 Hz; 3 = the 6.7 Hz "
        "default of the datasets built before 2026-12-18)",
    ),
    release_after_event_s: float | None = typer.Option(
        None,
        "--release-after-event-s",
        callback=_positive_or_unset,
        help="verification: nominal template this long after the scene's anomalies end (the "
        "deployed hold is 3 s); default: hold the strategy for the whole horizon",
    ),
    train_seed0: int | None = typer.Option(
        None, "--train-seed0", min=0, help="first train seed (scripted 0, onpolicy 2000000)"
    ),
    heldout_seed0: int | None = typer.Option(
        None, "--heldout-seed0", min=0, help="first held-out seed (scripted 1e6, onpolicy 4e6)"
    ),
    keyframes: str = typer.Option(
        "scripted",
        "--keyframes",
        help="scripted: the scripted driver at the trigger's first firing; onpolicy: EAMP's "
        "loop driven by --student, at one of its later questions (DAgger)",
    ),
    student: Path | None = typer.Option(
        None, "--student", help="onpolicy: student checkpoint (default: the shipped one)"
    ),
) -> None:
    """Build the physically verified distillation dataset (Algorithm 2)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from rich.console import Console
    from rich.markup import escape

    from eamp.distill.build import BuildConfig
    from eamp.distill.teachers import TEACHERS
    from eamp.distill.verify import VerifyConfig

    err = Console(stderr=True)
    if teacher not in TEACHERS:
        fail(f"unknown teacher {teacher!r}; known: {', '.join(sorted(TEACHERS))}")
    if train_label not in ("verified", "teacher"):
        fail(f"--train-label must be verified or teacher, not {train_label!r}")
    if keyframes not in ("scripted", "onpolicy"):
        fail(f"--keyframes must be scripted or onpolicy, not {keyframes!r}")
    onpolicy = keyframes == "onpolicy"
    if train_seed0 is None:
        train_seed0 = 2_000_000 if onpolicy else 0
    if heldout_seed0 is None:
        heldout_seed0 = 4_000_000 if onpolicy else 1_000_000
    if onpolicy:
        from services.strategy.config import DEFAULT_CHECKPOINT

        student = student or DEFAULT_CHECKPOINT
    elif student is not None:
        fail("--student is only used with --keyframes onpolicy")
    if heldout_seed0 < train_seed0 + 40 * max(n_train, 1) and heldout_seed0 >= train_seed0:
        fail("--heldout-seed0 must leave room for the train seeds (disjoint ranges)")
    cfg = BuildConfig(
        teacher=teacher,
        n_train=n_train,
        n_heldout=n_heldout,
        train_seed0=train_seed0,
        heldout_seed0=heldout_seed0,
        all_strategies=all_strategies,
        train_label=train_label,
        verify=VerifyConfig(
            horizon_s=horizon_s,
            control_every=control_every,
            release_after_event_s=release_after_event_s,
        ),
        keyframes=keyframes,
        student=None if student is None else str(student),
    )
    # what ends the build is said after the bars stop (their last redraw would erase a line
    # printed while they run)
    try:
        card = _build_with_bars(out, cfg, workers, resume, n_train, n_heldout, err)
    except (FileExistsError, ValueError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:  # the samples written so far stay: say how to go on
        err.print(
            f"[yellow]interrupted: the samples in {escape(str(out))} are kept; the same "
            "command with --resume continues the build[/yellow]",
            highlight=False,
        )
        raise typer.Exit(130) from None
    err.print((out / "DATASET_CARD.md").read_text(encoding="utf-8"))
    sys.stdout.write(json.dumps(card["splits"], sort_keys=True) + "\n")


def _build_with_bars(
    out: Path, cfg: Any, workers: int, resume: bool, n_train: int, n_heldout: int, err: Any
) -> dict[str, Any]:
    """``build_dataset`` with a progress bar per split; returns the card."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from eamp.distill.build import build_dataset

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=err,
    ) as bar:
        t_train = bar.add_task("train", total=n_train, info="")
        t_held = bar.add_task("heldout", total=n_heldout, info="")
        stats = {"rej": 0, "seen": 0}

        def on_result(res: dict, counts) -> None:
            stats["seen"] += 1
            stats["rej"] += res["status"] != "ok"
            info = f"rejected {stats['rej']}/{stats['seen']}"
            bar.update(t_train, completed=counts["train"], info=info)
            bar.update(t_held, completed=counts["heldout"], info="")

        return build_dataset(out, cfg, workers=workers, resume=resume, on_result=on_result)


def dataset_outcomes(
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="dataset directory"),
    split: str = typer.Option("train", "--split", help="train, heldout or all"),
    workers: int = typer.Option(2, "--workers", min=1, help="worker processes"),
) -> None:
    """Roll out every strategy for the samples that lack an outcome table (resumable).

    The `near-best` training label needs the table."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from eamp.distill.dataset import DatasetError, load_records
    from eamp.distill.outcomes import fill_outcomes

    err = Console(stderr=True)
    if split not in ("train", "heldout", "all"):
        fail(f"--split must be train, heldout or all, not {split!r}")
    try:
        load_records(data)
        with Progress(BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=err) as bar:
            task = bar.add_task("outcomes", total=None)

            def on_batch(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            res = fill_outcomes(
                data, split=None if split == "all" else split, workers=workers, on_batch=on_batch
            )
    except (DatasetError, ValueError) as exc:
        fail(str(exc))
    sys.stdout.write(json.dumps(res) + "\n")


def dataset_reverify(
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="dataset directory"),
    split: str = typer.Option("heldout", "--split", help="train, heldout or all"),
    event: str | None = typer.Option(None, "--event", help="only samples of this event"),
    limit: int | None = typer.Option(
        None, "--limit", min=1, help="the first N samples (by split, then seed)"
    ),
    control_every: int | None = typer.Option(
        None,
        "--control-every",
        min=1,
        max=10,
        help="world ticks per SMPC solve (default: as in build_config.json)",
    ),
    horizon_s: float | None = typer.Option(
        None, "--horizon-s", min=0.5, help="rollout length (default: as built)"
    ),
    min_ttc_s: float | None = typer.Option(
        None, "--min-ttc-s", min=0.0, help="safety margin: TTC (default: as built)"
    ),
    min_clearance_m: float | None = typer.Option(
        None, "--min-clearance-m", min=0.0, help="safety margin: clearance (default: as built)"
    ),
    release_after_event_s: float | None = typer.Option(
        None,
        "--release-after-event-s",
        callback=_positive_or_unset,
        help="nominal template this long after the anomalies end (default: as built)",
    ),
    margin_m: float = typer.Option(3.0, "--margin-m", min=0.0, help="near-best label margin"),
    workers: int = typer.Option(2, "--workers", min=1, help="worker processes"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
) -> None:
    """The labels the dataset would get under other verification settings, against its own.

    Read only: every strategy is rolled out again from the stored snapshots."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from eamp.distill.reverify import reverify

    err = Console(stderr=True, soft_wrap=True)  # never cut a path in an error message
    if split not in ("train", "heldout", "all"):
        fail(f"--split must be train, heldout or all, not {split!r}")
    given = {
        "control_every": control_every,
        "horizon_s": horizon_s,
        "min_ttc_s": min_ttc_s,
        "min_clearance_m": min_clearance_m,
        "release_after_event_s": release_after_event_s,
    }
    try:
        with Progress(BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=err) as bar:
            task = bar.add_task("reverify", total=None)
            report = reverify(
                data,
                {k: v for k, v in given.items() if v is not None},
                split=None if split == "all" else split,
                event=event,
                limit=limit,
                workers=workers,
                margin_m=margin_m,
                on_done=lambda done, total: bar.update(task, completed=done, total=total),
            )
    except ValueError as exc:  # DatasetError and pydantic's ValidationError included
        fail(str(exc))
    except KeyboardInterrupt:
        err.print("[yellow]interrupted (nothing was written)[/yellow]")
        raise typer.Exit(130) from None
    if json_out:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    out = Console()
    changed = {k: v for k, v in report["verify"].items() if report["stored_verify"][k] != v}
    out.print(
        f"{report['dataset']} ({report['split']}, event {report['event'] or 'any'}): "
        f"verification {changed or 'as stored'}",
        highlight=False,
    )
    out.print(
        f"{report['samples']} samples: label unchanged {report['label_same']} "
        f"({100 * report['label_agreement']:.1f} %), {report['dropped']} a rebuild would "
        f"drop; teacher verdict flipped {report['teacher_verdict_flips']}; near-best label "
        f"unchanged {report['near_best_same']} of {report['near_best_samples']}"
    )
    for what in ("label_changes", "teacher_verdict_changes"):
        for k, v in report[what].items():
            out.print(f"  {what.split('_')[0]} {k}: {v}")
    for ev, c in report["per_event"].items():
        out.print(f"  {ev}: {c['label_same']} / {c['samples']} unchanged")


def train_student(
    kind: str = typer.Option(..., "--kind", help="compact (torch, from scratch) or lora (PEFT)"),
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="dataset directory"),
    extra_data: list[Path] = typer.Option(
        [],
        "--extra-data",
        help="compact: more datasets whose train splits are added (repeatable), e.g. "
        "on-policy keyframes (`eamp dataset build --keyframes onpolicy`)",
    ),
    label: str = typer.Option(
        "verified",
        "--label",
        help="compact: training label. verified: the stored label (what held-out SAcc is "
        "scored against); near-best: s* only if within --margin-m of the best feasible "
        "strategy, else the best (needs `eamp dataset outcomes`)",
    ),
    extra_label: list[str] = typer.Option(
        [],
        "--extra-label",
        help="compact: training label of --extra-data (default: --label); once for all, or "
        "once per --extra-data in the same order",
    ),
    margin_m: float = typer.Option(
        3.0, "--margin-m", min=0.0, help="near-best: allowed regret of s* in metres of progress"
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="compact: checkpoint file (default, in EAMP's checkout only: the strategy "
        "service's shipped checkpoint); "
        "lora: adapter directory (default data/distill/lora-adapter)",
    ),
    seed: int = typer.Option(0, "--seed", help="compact: member k is trained from seed + k"),
    members: int | None = typer.Option(
        None,
        "--members",
        min=1,
        max=16,
        help="compact: nets trained from successive seeds and averaged (one file); each "
        "adds about 1 ms per decision on one CPU thread (default 5)",
    ),
    epochs: int | None = typer.Option(
        None, "--epochs", min=1, help="max epochs (compact 200, lora 3)"
    ),
    patience: int | None = typer.Option(
        None,
        "--patience",
        min=1,
        help="epochs without a lower validation loss before stopping (compact 25, lora 2)",
    ),
    lr: float | None = typer.Option(None, "--lr", min=1e-12, help="learning rate"),
    threads: int = typer.Option(2, "--threads", min=1, max=64, help="torch threads"),
    kind_dropout: float | None = typer.Option(
        None,
        "--kind-dropout",
        min=0.0,
        max=0.95,
        help="compact: hide each training sample's event kind with this probability, so the "
        "student also decides when a trigger names no kind (PCS, OCP; default 0.5)",
    ),
    model_path: Path | None = typer.Option(
        None, "--model-path", help="lora: local Qwen3-VL directory"
    ),
    rank: int | None = typer.Option(None, "--rank", min=1, help="lora rank (default 16)"),
    alpha: int | None = typer.Option(None, "--alpha", min=1, help="lora alpha (default 32)"),
    limit: int | None = typer.Option(None, "--limit", min=1, help="lora: use the first N samples"),
    max_pixels: int | None = typer.Option(
        None,
        "--max-pixels",
        min=1,
        help="lora: cap on the resized image area (the checkpoint's own by default); the "
        "adapter records it and the services load with it",
    ),
    device: str = typer.Option(
        "auto", "--device", help="lora: auto (CUDA when torch sees one), cpu, cuda[:N]"
    ),
) -> None:
    """Distil the verified dataset into a student (eq. 13); seeded, early-stopped."""
    from rich.console import Console

    from eamp.distill.dataset import LABEL_RULES, DatasetError
    from eamp.distill.train import extra_rules
    from shared.vlm.errors import VLMError

    err = Console(stderr=True)
    if extra_label and not extra_data:
        fail("--extra-label needs --extra-data")
    try:
        extra_rules(extra_label or None, label, len(extra_data))
    except ValueError as exc:
        fail(f"--extra-label: {exc}")
    for name, value in (("--label", label), *(("--extra-label", v) for v in extra_label)):
        if value not in LABEL_RULES:
            fail(f"{name} must be one of {', '.join(LABEL_RULES)}, not {value!r}")
    lora_only = {
        "--model-path": model_path,
        "--rank": rank,
        "--alpha": alpha,
        "--limit": limit,
        "--max-pixels": max_pixels,
        "--device": None if device == "auto" else device,
    }
    if kind == "compact" and (given := [k for k, v in lora_only.items() if v is not None]):
        fail(f"{', '.join(given)}: for --kind lora only")
    compact_only = {
        "--extra-data": extra_data or None,
        "--label": None if label == "verified" else label,
        "--extra-label": extra_label or None,
        "--members": members,
        "--kind-dropout": kind_dropout,
    }
    if kind == "lora" and (given := [k for k, v in compact_only.items() if v is not None]):
        fail(f"{', '.join(given)}: for --kind compact only")
    from shared.vlm.qwen import DEVICE_PATTERN

    if not re.fullmatch(DEVICE_PATTERN, device):
        fail(f"--device {device!r}: give auto, cpu, mps, cuda or cuda:N")
    if kind == "compact" and out is None:
        from services.strategy.config import DEFAULT_CHECKPOINT
        from shared.checkout import ShippedCheckpointError, default_output

        try:
            out = default_output(DEFAULT_CHECKPOINT, "EAMP_STRATEGY_CHECKPOINT_PATH")
        except ShippedCheckpointError as exc:
            fail(str(exc))
    if kind == "compact" and out.is_dir():  # found now, not after the training
        fail(f"--out {out} is a directory: give the checkpoint's file name")
    try:
        if kind == "compact":
            card = _train_compact_cli(
                data,
                out,
                err,
                epochs=epochs or 200,
                patience=patience or 25,
                lr=lr or 3e-3,
                seed=seed,
                members=members or 5,
                threads=threads,
                kind_dropout=0.5 if kind_dropout is None else kind_dropout,
                extra_data=extra_data,
                label_rule=label,
                extra_label_rule=extra_label or None,
                margin_m=margin_m,
            )
        elif kind == "lora":
            if model_path is None:
                fail("--kind lora needs --model-path (a local Qwen3-VL directory)")
            from eamp.distill.train import train_lora_student

            card = train_lora_student(
                data,
                model_path,
                out or (DEFAULT_DATA / "lora-adapter"),
                epochs=epochs or 3,
                lr=lr or 2e-4,
                rank=rank or 16,
                alpha=alpha or 32,
                seed=seed,
                threads=threads,
                limit=limit,
                patience=patience or 2,
                max_pixels=max_pixels,
                device=device,
            )
            err.print(
                f"adapter saved to {card['adapter_dir']}: train loss {card['train_loss']}, "
                f"val loss {card['val_loss']}"
            )
        else:
            fail(f"unknown --kind {kind!r}; known: compact, lora")
    except (DatasetError, VLMError) as exc:  # a model directory the docs say how to give
        fail(str(exc))
    sys.stdout.write(
        json.dumps({k: v for k, v in card.items() if k not in ("history", "members")}, default=str)
        + "\n"
    )


def _train_compact_cli(data: Path, out: Path, err, **opts) -> dict:
    """``train_compact`` with a progress bar; ``opts`` are its keyword arguments."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from eamp.distill.train import train_compact

    members = opts["members"]
    with Progress(
        TextColumn("compact student {task.fields[member]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=err,
    ) as bar:
        task = bar.add_task("train", total=opts["epochs"], info="", member=f"1/{members}")

        def progress(member: int, stats) -> None:
            info = f"train {stats.train_loss:.4f}"
            if stats.val_loss is not None:
                info += f" val {stats.val_loss:.4f} acc {stats.val_acc:.3f}"
            bar.update(task, completed=stats.epoch + 1, info=info, member=f"{member + 1}/{members}")
            err.log(f"member {member + 1}/{members} epoch {stats.epoch}: {info}")

        card = train_compact(data, out, progress=progress, **opts)
    err.print(
        f"checkpoint {out} ({out.stat().st_size / 1e6:.2f} MB, {members} member(s)): best "
        f"epochs {[m['best_epoch'] for m in card['members']]}, val loss "
        f"{_fmt(card['final']['val_loss'])}, val acc {_fmt(card['final']['val_acc'])}"
    )
    return card


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


def bench_exp1(
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="dataset directory"),
    checkpoint: Path | None = typer.Option(
        None, "--checkpoint", help="compact student (default: the shipped checkpoint)"
    ),
    hf_model: Path | None = typer.Option(None, "--hf-model", help="local Qwen3-VL directory"),
    hf_adapter: Path | None = typer.Option(None, "--hf-adapter", help="PEFT LoRA adapter"),
    out_dir: Path | None = typer.Option(
        None, "--out", "--out-dir", help="table + Fig. 4 PNGs (default <data>/exp1)"
    ),
    as_json: bool = typer.Option(False, "--json", help="one JSON object on stdout"),
    limit: int | None = typer.Option(None, "--limit", min=1, help="first N held-out samples"),
) -> None:
    """Experiment 1: SAcc and latency per model on the held-out split (Table II, Fig. 4)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from rich.console import Console
    from rich.table import Table

    from eamp.distill.dataset import DatasetError
    from eamp.distill.exp1 import markdown_table, plot_fig4, run_exp1

    err = Console(stderr=True)
    try:
        with err.status("Experiment 1 ..."):
            result = run_exp1(
                data, checkpoint, hf_model=hf_model, hf_adapter=hf_adapter, limit=limit
            )
    except DatasetError as exc:
        fail(str(exc))
    target = out_dir or (data / "exp1")
    target.mkdir(parents=True, exist_ok=True)
    md = markdown_table(result)
    write_atomic(target / "exp1.md", md)
    write_json(target / "exp1.json", result, indent=2)
    result["table_md"] = str(target / "exp1.md")
    result["plots"] = [str(p) for p in plot_fig4(result, target)]
    if as_json:
        sys.stdout.write(json.dumps(result) + "\n")
        return
    table = Table(title=f"Experiment 1 ({result['n_heldout']} held-out)")
    for col in ("model", "deployment", "latency_ms", "sacc"):
        table.add_column(col)
    for r in result["rows"]:
        lat = "-" if r["latency_ms"] is None else f"{r['latency_ms']:.3f}"
        table.add_row(r["model"], r["deployment"], lat, f"{r['sacc']:.3f}")
    Console().print(table)
    err.print(f"table: {result['table_md']}; plots: {', '.join(result['plots'])}")
