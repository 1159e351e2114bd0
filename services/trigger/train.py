"""``eamp train gate``: render clips with the world simulator and train the compact gate.

Seeded end to end (data, initialisation, batching), torch threads limited, early stopping
on the validation loss. Writes ``compact.pt`` (a few hundred kB) and ``compact.json`` (a
card: data, seeds, metrics, the command) to services/trigger/checkpoints/.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import typer

from services.trigger.dataset import ClipSet
from shared.checkout import ShippedCheckpointError, default_output
from shared.cli import fail
from shared.files import replacing, write_json

if TYPE_CHECKING:
    from services.trigger.model import GateNet, ModelConfig

CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 40
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    patience: int = 6
    seed: int = 0
    threads: int = 1


def _tensors(cs: ClipSet):
    import torch

    return (
        torch.from_numpy(cs.image),
        torch.from_numpy(cs.objects),
        torch.from_numpy(cs.mask),
        torch.from_numpy(cs.ego),
        torch.from_numpy(cs.labels),
        torch.from_numpy(cs.weight),
    )


def _forward(net, image, objects, mask, ego):
    return net(image.float() / 255.0, objects, mask, ego)


def evaluate(
    net: GateNet, cs: ClipSet, kind_index: list[int] | None = None, threshold: float = 0.5
) -> tuple[dict[str, Any], np.ndarray]:
    """Loss-free metrics on a clip set: the gate bit (any counted kind) and per kind."""
    import torch

    net.eval()
    image, objects, mask, ego, labels, weight = _tensors(cs)
    with torch.inference_mode():
        probs = torch.cat(
            [
                torch.sigmoid(
                    _forward(
                        net,
                        image[i : i + 256],
                        objects[i : i + 256],
                        mask[i : i + 256],
                        ego[i : i + 256],
                    )
                )
                for i in range(0, len(cs), 256)
            ]
        ).numpy()
    idx = kind_index if kind_index is not None else list(range(labels.shape[1]))
    y = labels.numpy()[:, idx].max(axis=1) > 0
    w = weight.numpy()[:, idx].min(axis=1) > 0
    pred = probs[:, idx].max(axis=1) >= threshold
    keep = w | y
    acc = float((pred[keep] == y[keep]).mean()) if keep.any() else float("nan")
    tp = float((pred & y).sum())
    out = {
        "clips": len(cs),
        "accuracy": round(acc, 4),
        "recall": round(tp / max(1.0, float(y.sum())), 4),
        "precision": round(tp / max(1.0, float(pred[keep].sum())), 4),
        "positive_rate": round(float(y.mean()), 4),
        "per_kind": {},
    }
    for i, k in enumerate(cs.kinds):
        yk = labels.numpy()[:, i] > 0
        pk = probs[:, i] >= threshold
        out["per_kind"][k] = {
            "positives": int(yk.sum()),
            "recall": round(float((pk & yk).sum()) / max(1, int(yk.sum())), 4),
        }
    return out, probs


def train_gate(
    train: ClipSet,
    val: ClipSet,
    model_cfg: ModelConfig | None = None,
    cfg: TrainConfig | None = None,
    progress: bool = True,
    log: Callable[[str], object] = print,
) -> tuple[GateNet, dict[str, Any]]:
    """Train a GateNet on ``train`` with early stopping on ``val``; (net, history)."""
    import torch

    from services.trigger.model import GateNet, ModelConfig

    cfg = cfg or TrainConfig()
    model_cfg = model_cfg or ModelConfig(kinds=train.kinds)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    net = GateNet(model_cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    tr = _tensors(train)
    va = _tensors(val)
    pos = train.labels.sum(0)
    neg = len(train) - pos
    pos_weight = torch.tensor(np.clip(neg / np.maximum(pos, 1.0), 1.0, 8.0), dtype=torch.float32)
    loss_fn = torch.nn.BCEWithLogitsLoss(reduction="none", pos_weight=pos_weight)

    def batch_loss(b):
        image, objects, mask, ego, labels, weight = b
        raw = loss_fn(_forward(net, image, objects, mask, ego), labels)
        return (raw * weight).sum() / weight.sum().clamp(min=1.0)

    best = (float("inf"), None, -1)
    history = []
    n = len(train)
    bar = None
    if progress:
        from rich.progress import Progress

        bar = Progress(transient=False, console=_stderr_console())
        bar.start()
        task = bar.add_task("training gate", total=cfg.epochs)
    try:
        for epoch in range(cfg.epochs):
            net.train()
            perm = torch.randperm(n, generator=gen)
            total = 0.0
            for i in range(0, n, cfg.batch_size):
                idx = perm[i : i + cfg.batch_size]
                loss = batch_loss([t[idx] for t in tr])
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            net.eval()
            with torch.inference_mode():
                vloss = float(
                    sum(
                        batch_loss([t[i : i + 256] for t in va]) * len(va[0][i : i + 256])
                        for i in range(0, len(val), 256)
                    )
                    / max(1, len(val))
                )
            history.append({"epoch": epoch, "train_loss": total / n, "val_loss": vloss})
            if vloss < best[0] - 1e-5:
                best = (vloss, {k: v.clone() for k, v in net.state_dict().items()}, epoch)
            if bar is not None:
                bar.update(task, advance=1, description=f"epoch {epoch} val {vloss:.4f}")
            if epoch - best[2] >= cfg.patience:
                log(f"early stop at epoch {epoch} (best {best[2]}, val loss {best[0]:.4f})")
                break
    finally:
        if bar is not None:
            bar.stop()
    assert best[1] is not None
    net.load_state_dict(best[1])
    net.eval()
    return net, {"history": history, "best_epoch": best[2], "best_val_loss": best[0]}


def save_checkpoint(net: GateNet, path: Path, card: dict) -> None:
    import torch

    from services.trigger.backends.compact import CHECKPOINT_FORMAT

    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "config": net.cfg.to_dict(), "state_dict": state}
    with replacing(path) as tmp:  # (an interrupted save leaves the old checkpoint whole)
        torch.save(payload, tmp)
    write_json(path.with_suffix(".json"), card, indent=2, sort_keys=True)


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def gate(
    out: Path | None = typer.Option(
        None,
        help="checkpoint to write (default, in EAMP's checkout only: the shipped "
        "checkpoints/compact.pt)",
    ),
    train_per_scenario: int = typer.Option(14, min=1, help="training seeds per scenario"),
    val_per_scenario: int = typer.Option(3, min=1, help="validation seeds per scenario"),
    keyframes_factor: int = typer.Option(
        3, min=1, help="keyframes gets this many times more seeds"
    ),
    epochs: int = typer.Option(40, min=1, help="training epochs"),
    seed: int = typer.Option(0, min=0, help="seed of initialisation and batching"),
    threads: int = typer.Option(
        1, min=1, help="torch threads (1 is fastest on a busy 2-core machine)"
    ),
    no_image: bool = typer.Option(False, "--no-image", help="objects only (ablation)"),
    no_objects: bool = typer.Option(False, "--no-objects", help="pixels only (ablation)"),
    max_time_s: float = typer.Option(45.0, min=0.05, help="episode length cap (sim s)"),
    cache: Path = typer.Option(
        None, help="cache rendered episodes here (clear it when the world changes)"
    ),
) -> None:
    """Train the compact PC-SET gate on clips rendered by the world simulator."""
    from rich.progress import Progress

    from services.trigger import splits
    from services.trigger.dataset import render_clips
    from services.trigger.model import ModelConfig

    console = _stderr_console()
    if no_image and no_objects:
        fail("--no-image and --no-objects together leave the gate no input")
    if out is None:
        try:
            out = default_output(CHECKPOINTS / "compact.pt", "EAMP_TRIGGER_CHECKPOINT")
        except ShippedCheckpointError as exc:
            fail(str(exc))
    scen = splits.available()
    tr_specs = splits.episodes("train", train_per_scenario, scen, keyframes_factor)
    va_specs = splits.episodes("val", val_per_scenario, scen, keyframes_factor)
    with Progress(console=console) as bar:
        task = bar.add_task("rendering clips", total=len(tr_specs) + len(va_specs))
        step = lambda spec: bar.update(task, advance=1, description=f"{spec.scenario}/{spec.seed}")  # noqa: E731
        train = render_clips(tr_specs, step, cache, max_time_s=max_time_s)
        val = render_clips(va_specs, step, cache, max_time_s=max_time_s)
    console.print(f"train clips {len(train)} {train.positives()}; val clips {len(val)}")
    mcfg = ModelConfig(use_image=not no_image, use_objects=not no_objects, kinds=train.kinds)
    tcfg = TrainConfig(epochs=epochs, seed=seed, threads=threads)
    net, hist = train_gate(train, val, mcfg, tcfg, log=console.print)
    metrics, _ = evaluate(net, val)
    n_params = sum(p.numel() for p in net.parameters())
    card = {
        "model": "eamp compact gate (GateNet)",
        "config": mcfg.to_dict(),
        "train": {
            "episodes": len(tr_specs),
            "clips": len(train),
            "positives": train.positives(),
            "scenarios": scen,
            "seeds": f"{splits.TRAIN_SEED0}..+{train_per_scenario} "
            f"per scenario (keyframes x{keyframes_factor})",
        },
        "val": {
            "episodes": len(va_specs),
            "clips": len(val),
            "positives": val.positives(),
            "seeds": f"{splits.VAL_SEED0}..+{val_per_scenario} per scenario",
        },
        "held_out_seeds": f">= {splits.TEST_SEED0} (eamp bench trigger)",
        "training": {
            **tcfg.__dict__,
            "best_epoch": hist["best_epoch"],
            "best_val_loss": round(hist["best_val_loss"], 5),
            "epochs_run": len(hist["history"]),
        },
        "val_metrics": metrics,
        "parameters": n_params,
        "command": "eamp train gate " + " ".join(sys.argv[3:]),
    }
    save_checkpoint(net, out, card)
    console.print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB), val {metrics}")
