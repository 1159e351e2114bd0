"""PEFT LoRA fine-tuning of a Qwen3-VL on (images, prompt, answer) samples.

Adapters go on the language model's attention and MLP projections only (never the vision tower),
the loss covers the answer tokens only (same `build_inputs` as inference), runs are seeded, and
training stops early on validation loss. The adapter directory reloads with
`QwenVL.load(model_path, adapter_path=...)` and gives the same outputs.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.files import write_json
from shared.vlm.errors import VLMError

if TYPE_CHECKING:
    from PIL import Image

log = logging.getLogger(__name__)

#: Language-model projections only (PEFT full-matches this against module names).
LORA_TARGET_REGEX = (
    r"model\.language_model\.layers\.\d+\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj)"
)
METRICS_FILE = "lora_metrics.json"


@dataclass
class VLSample:
    """One supervised example: the frames, the user prompt, and the answer to learn."""

    images: list[Image.Image]
    prompt: str
    answer: str
    system: str | None = None


@dataclass
class LoraReport:
    """What a run did; also saved as `lora_metrics.json` in the adapter directory."""

    adapter_dir: str
    model_path: str
    epochs_run: int
    best_epoch: int  # 1-based epoch whose adapter was saved
    stopped_early: bool
    train_loss: list[float]  # mean answer-token loss per epoch (while training)
    val_loss: list[float]  # per epoch, empty without validation samples
    final_train_loss: float  # saved adapter, eval mode, over the training samples
    final_val_loss: float | None
    trainable_params: int
    total_params: int
    rank: int
    alpha: int
    lr: float
    seed: int
    patience: int
    n_train: int
    n_val: int
    seconds: float
    target_modules: str = LORA_TARGET_REGEX
    adapted_modules: list[str] = field(default_factory=list)
    max_pixels: int | None = None  # the image cap it was trained with (QwenVL.load takes it)
    base_config_sha256: str = ""  # of the base's config.json (a load on another base warns)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _sample_inputs(
    tokenizer: Any, image_processor: Any, samples: Sequence[VLSample], device: str
) -> list:
    from shared.vlm.qwen import build_inputs

    out = []
    for i, s in enumerate(samples):
        if not s.answer:
            raise VLMError(f"sample {i} has an empty answer")
        b = build_inputs(tokenizer, image_processor, s.images, s.prompt, s.system, s.answer)
        out.append({k: v.to(device) for k, v in b.items()})
    return out


def _mean_loss(model: Any, batches: list[dict]) -> float:
    """Token-weighted mean loss of answer tokens over `batches` (eval mode, no grad)."""
    import torch

    total, tokens = 0.0, 0
    model.eval()
    with torch.no_grad():
        for b in batches:
            n = int((b["labels"][:, 1:] != -100).sum())
            total += float(model(**b).loss) * n
            tokens += n
    return total / max(tokens, 1)


def train_lora(
    model_path: str | Path,
    samples: Sequence[VLSample],
    out_dir: str | Path,
    *,
    epochs: int = 3,
    lr: float = 2e-4,
    rank: int = 16,
    alpha: int = 32,
    seed: int = 0,
    val_samples: Sequence[VLSample] | None = None,
    patience: int = 2,
    progress: bool = True,
    max_pixels: int | None = None,
    grad_accum: int = 1,
    max_grad_norm: float = 1.0,
    num_threads: int | None = 2,
    device: str = "auto",
) -> LoraReport:
    """Train a LoRA adapter on `samples` and save it (plus `lora_metrics.json`) into `out_dir`.

    Batch size 1 (frames differ in size), AdamW with gradient clipping at `max_grad_norm`,
    `grad_accum` steps per update, seeded shuffling.
    With `val_samples`, the adapter of the best validation epoch is kept and training stops after
    `patience` epochs without improvement. `num_threads` caps torch threads for the run;
    `device` is auto (CUDA if available, else CPU), cpu or cuda[:n]. Weights train in float32.
    """
    import torch
    from peft import LoraConfig, get_peft_model
    from transformers import AutoModelForImageTextToText, AutoTokenizer

    from shared.vlm.qwen import (
        _check_model_dir,
        config_digest,
        load_image_processor,
        resolve_device,
    )

    if not samples:
        raise VLMError("train_lora needs at least one sample")
    if epochs < 1 or rank < 1 or grad_accum < 1 or patience < 1:
        raise VLMError("epochs, rank, grad_accum and patience must be >= 1")
    model_path = Path(model_path)
    _check_model_dir(model_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(max(1, min(num_threads, old_threads)))
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            tokenizer = AutoTokenizer.from_pretrained(str(model_path), local_files_only=True)
            image_processor = load_image_processor(model_path, max_pixels)
            base = AutoModelForImageTextToText.from_pretrained(
                str(model_path), dtype=torch.float32, local_files_only=True
            )
            config = LoraConfig(
                r=rank,
                lora_alpha=alpha,
                lora_dropout=0.0,
                bias="none",
                target_modules=LORA_TARGET_REGEX,
            )
            target = resolve_device(device)
            model = get_peft_model(base.to(target), config)
            report = _fit(
                model,
                _sample_inputs(tokenizer, image_processor, samples, target),
                _sample_inputs(tokenizer, image_processor, val_samples or [], target),
                epochs=epochs,
                lr=lr,
                seed=seed,
                patience=patience,
                progress=progress,
                grad_accum=grad_accum,
                max_grad_norm=max_grad_norm,
            )
            model.save_pretrained(str(out))
    finally:
        torch.set_num_threads(old_threads)

    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    adapted = sorted(
        name.removeprefix("base_model.model.")
        for name, module in model.named_modules()
        if hasattr(module, "lora_A") and len(getattr(module, "lora_A", {})) > 0
    )
    result = LoraReport(
        adapter_dir=str(out),
        model_path=str(model_path),
        trainable_params=trainable,
        total_params=sum(p.numel() for p in model.parameters()),
        rank=rank,
        alpha=alpha,
        lr=lr,
        seed=seed,
        patience=patience,
        n_train=len(samples),
        n_val=len(val_samples or []),
        seconds=time.perf_counter() - started,
        adapted_modules=adapted,
        max_pixels=max_pixels,
        base_config_sha256=config_digest(model_path),
        **report,
    )
    write_json(out / METRICS_FILE, result.to_dict(), indent=2)
    log.info(
        "LoRA adapter saved to %s: %d epochs, train loss %.4f -> %.4f",
        out,
        result.epochs_run,
        result.train_loss[0],
        result.train_loss[-1],
    )
    return result


def _fit(
    model: Any,
    train: list[dict],
    val: list[dict],
    *,
    epochs: int,
    lr: float,
    seed: int,
    patience: int,
    progress: bool,
    grad_accum: int,
    max_grad_norm: float,
) -> dict[str, Any]:
    import torch
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    order_rng = torch.Generator().manual_seed(seed)
    train_loss: list[float] = []
    val_loss: list[float] = []
    best = math.inf
    best_epoch = 0
    best_state: dict[str, torch.Tensor] | None = None
    stale = 0
    stopped_early = False
    bar = Progress(
        TextColumn("[bold]LoRA[/] epoch {task.fields[epoch]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=not progress,
        transient=False,
    )
    with bar:
        task = bar.add_task("train", total=epochs * len(train), epoch=1, loss=float("nan"))
        for epoch in range(1, epochs + 1):
            model.train()
            order = torch.randperm(len(train), generator=order_rng).tolist()
            total, tokens = 0.0, 0
            optimizer.zero_grad(set_to_none=True)
            for step, idx in enumerate(order, start=1):
                batch = train[idx]
                loss = model(**batch).loss
                (loss / grad_accum).backward()
                if step % grad_accum == 0 or step == len(order):
                    torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
                    optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
                n = int((batch["labels"][:, 1:] != -100).sum())
                total += float(loss.detach()) * n
                tokens += n
                bar.update(task, advance=1, epoch=epoch, loss=total / max(tokens, 1))
            train_loss.append(total / max(tokens, 1))
            if val:
                v = _mean_loss(model, val)
                val_loss.append(v)
                log.info("epoch %d train %.4f val %.4f", epoch, train_loss[-1], v)
                if v < best - 1e-6:
                    best, best_epoch, stale = v, epoch, 0
                    best_state = {
                        k: t.detach().clone() for k, t in model.state_dict().items() if "lora_" in k
                    }
                else:
                    stale += 1
                    if stale >= patience:
                        stopped_early = epoch < epochs
                        break
            else:
                best_epoch = epoch
                log.info("epoch %d train %.4f", epoch, train_loss[-1])
    if best_state is not None:
        model.load_state_dict(best_state, strict=False)
    model.eval()
    return {
        "epochs_run": len(train_loss),
        "best_epoch": best_epoch,
        "stopped_early": stopped_early,
        "train_loss": train_loss,
        "val_loss": val_loss,
        "final_train_loss": _mean_loss(model, train),
        "final_val_loss": _mean_loss(model, val) if val else None,
    }
