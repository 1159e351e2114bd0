"""Local Qwen3-VL inference (optionally with a PEFT LoRA adapter), and the one input builder that
inference and LoRA training share, so both see byte-identical prompts.

`Qwen3VLProcessor` cannot be built here (its video processor needs torchvision), so the chat
template is written out explicitly and images go through `Qwen2VLImageProcessorPil`; the same path
works for the tiny offline model and for real Qwen3-VL checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

from shared.vlm.errors import VLMError

if TYPE_CHECKING:
    from PIL import Image

log = logging.getLogger(__name__)

IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"
IMAGE_PAD = "<|image_pad|>"

DType = Literal["float32", "bfloat16", "float16", "auto"]
_DTYPES: tuple[str, ...] = get_args(DType)
#: what a device setting may say: auto (CUDA when torch sees one), cpu, cuda, cuda:N, mps
DEVICE_PATTERN = r"^(auto|cpu|mps|cuda(:\d+)?)$"
#: the `model_type`s of config.json this path is written for (chat format, M-RoPE, deepstack)
QWEN3_VL_TYPES = ("qwen3_vl", "qwen3_vl_moe")
ADAPTER_WEIGHTS = ("adapter_model.safetensors", "adapter_model.bin")


def _image_block(n_pad: int) -> str:
    return VISION_START + IMAGE_PAD * n_pad + VISION_END


def build_inputs(
    tokenizer: Any,
    image_processor: Any,
    images: Sequence[Image.Image],
    prompt: str,
    system: str | None = None,
    answer: str | None = None,
) -> dict[str, Any]:
    """Model inputs (batch of one) for the Qwen chat format:

    `<|im_start|>system\\n{system}<|im_end|>\\n` (only if given), then
    `<|im_start|>user\\n` + one `<|vision_start|><|image_pad|>*n<|vision_end|>` block per image +
    `{prompt}<|im_end|>\\n<|im_start|>assistant\\n`, with n = t*h*w / merge^2 of that image's grid.
    With `answer`, the sequence continues with `{answer}<|im_end|>` and `labels` are -100 everywhere
    except those answer tokens (the closing `<|im_end|>` included, so the model learns to stop).
    Returns input_ids, attention_mask, mm_token_type_ids (1 on image pads), and, when there are
    images, pixel_values and image_grid_thw; all torch tensors.
    """
    import torch

    images = list(images)
    merge = int(getattr(image_processor, "merge_size", 2))
    vision: dict[str, Any] = {}
    pads: list[int] = []
    if images:
        vision = dict(
            image_processor(images=[im.convert("RGB") for im in images], return_tensors="pt")
        )
        grid = vision["image_grid_thw"]
        pads = [int(t * h * w) // (merge * merge) for t, h, w in grid.tolist()]

    head = ""
    if system is not None:
        head += f"{IM_START}system\n{system}{IM_END}\n"
    head += IM_START
    user = "user\n"  # the user text is encoded apart when no image block closes it off
    if pads:
        head += user + "".join(_image_block(n) for n in pads)
        user = ""
    # the prompt (it holds a description from a gate or a client) is text: a special token
    # spelt in it stays those characters and cannot close the turn or add image pads
    ids: list[int] = tokenizer.encode(head, add_special_tokens=False)
    ids += tokenizer.encode(user + prompt, add_special_tokens=False, split_special_tokens=True)
    ids += tokenizer.encode(f"{IM_END}\n{IM_START}assistant\n", add_special_tokens=False)
    labels: list[int] = [-100] * len(ids)
    if answer is not None:
        answer_ids = tokenizer.encode(answer, add_special_tokens=False)
        answer_ids.append(tokenizer.convert_tokens_to_ids(IM_END))
        ids += answer_ids
        labels += answer_ids

    image_pad_id = tokenizer.convert_tokens_to_ids(IMAGE_PAD)
    input_ids = torch.tensor([ids], dtype=torch.long)
    mm = (input_ids == image_pad_id).to(torch.int32)
    if int(mm.sum()) != sum(pads):
        raise VLMError(
            f"prompt expands to {int(mm.sum())} image-pad tokens but the images need {sum(pads)};"
            " does the system text contain a vision special token?"
        )
    out: dict[str, Any] = {
        "input_ids": input_ids,
        "attention_mask": torch.ones_like(input_ids),
        "mm_token_type_ids": mm,
    }
    if images:
        out["pixel_values"] = vision["pixel_values"]
        out["image_grid_thw"] = vision["image_grid_thw"]
    if answer is not None:
        out["labels"] = torch.tensor([labels], dtype=torch.long)
    return out


def load_image_processor(model_path: str | Path, max_pixels: int | None = None) -> Any:
    """The checkpoint's image processor as `Qwen2VLImageProcessorPil` (patch/merge from its
    `preprocessor_config.json`); `max_pixels` caps the resized area (fewer vision tokens)."""
    from transformers import Qwen2VLImageProcessorPil

    if max_pixels is not None and max_pixels < 1:
        raise VLMError(f"max_pixels must be a positive pixel count, got {max_pixels}")
    processor = Qwen2VLImageProcessorPil.from_pretrained(str(model_path), local_files_only=True)
    if max_pixels is not None:
        # the checkpoint's minimum area is lowered too when it exceeds the cap
        low = min(int(processor.size.shortest_edge or 0), int(max_pixels))
        processor = Qwen2VLImageProcessorPil.from_pretrained(
            str(model_path),
            local_files_only=True,
            size={"shortest_edge": low, "longest_edge": int(max_pixels)},
        )
    return processor


def resolve_device(device: str) -> str:
    """`auto` means the first CUDA GPU when torch sees one, else the CPU."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def _check_model_dir(model_path: Path) -> None:
    """One line on what is wrong with a model directory, before transformers reads it."""
    if not model_path.exists():
        raise VLMError(f"model path {model_path} does not exist")
    if not model_path.is_dir():
        raise VLMError(f"model path {model_path} is not a directory")
    missing = [
        f for f in ("config.json", "preprocessor_config.json") if not (model_path / f).exists()
    ]
    if not (model_path / "tokenizer.json").exists() and not (model_path / "vocab.json").exists():
        missing.append("tokenizer.json")
    if missing:
        raise VLMError(f"model path {model_path} lacks {', '.join(missing)}")
    try:
        kind = json.loads((model_path / "config.json").read_text(encoding="utf-8"))["model_type"]
    except (ValueError, KeyError, TypeError) as exc:
        raise VLMError(f"{model_path / 'config.json'} has no model_type ({exc})") from None
    if kind not in QWEN3_VL_TYPES:
        raise VLMError(
            f"model path {model_path} holds a {kind!r} model; this path is written for "
            f"Qwen3-VL (model_type {' or '.join(QWEN3_VL_TYPES)})"
        )


def config_digest(model_path: Path) -> str:
    """sha256 of the base's config.json: an adapter records the base it was trained on."""
    return hashlib.sha256((Path(model_path) / "config.json").read_bytes()).hexdigest()


def adapter_digest(adapter: Path) -> str:
    """sha256 (16 hex) of an adapter's config and weights: which adapter answered."""
    h = hashlib.sha256()
    for name in ("adapter_config.json", *ADAPTER_WEIGHTS):
        f = Path(adapter) / name
        if f.is_file():
            h.update(name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def model_digest(model_path: Path) -> str:
    """sha256 (16 hex) of a model directory's config.json and the names and sizes of its
    weight files. The weights themselves (16 GB for 8B) are not read: a base is replaced,
    not retrained in place, and its config or sizes then differ."""
    root = Path(model_path)
    h = hashlib.sha256((root / "config.json").read_bytes())
    for f in sorted(root.glob("*.safetensors")) + sorted(root.glob("*.bin")):
        h.update(f"{f.name}:{f.stat().st_size}".encode())
    return h.hexdigest()[:16]


def _check_adapter_dir(adapter: Path) -> dict[str, Any]:
    """One line on what is wrong with an adapter directory; its training report, if any."""
    if not adapter.exists():
        raise VLMError(f"adapter path {adapter} does not exist")
    if not adapter.is_dir():
        raise VLMError(f"adapter path {adapter} is not a directory")
    if not (adapter / "adapter_config.json").exists():
        raise VLMError(f"adapter path {adapter} has no adapter_config.json")
    if not any((adapter / f).exists() for f in ADAPTER_WEIGHTS):
        raise VLMError(f"adapter path {adapter} has no weights ({' or '.join(ADAPTER_WEIGHTS)})")
    from shared.vlm.lora import METRICS_FILE

    try:
        report = json.loads((adapter / METRICS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}  # an adapter trained elsewhere
    return report if isinstance(report, dict) else {}


def _adapter_pixels(adapter: Path | None, report: dict[str, Any], asked: int | None) -> int | None:
    trained = report.get("max_pixels")
    if asked is None:
        return trained
    if adapter is not None and "max_pixels" in report and trained != asked:
        log.warning(
            "max_pixels %s, but adapter %s was trained with %s: the image-token counts differ",
            asked,
            adapter,
            trained,
        )
    return asked


@dataclass
class QwenVL:
    """A loaded Qwen3-VL (+ optional LoRA adapter) with its tokenizer and image processor."""

    model: Any
    tokenizer: Any
    image_processor: Any
    model_path: Path
    adapter_path: Path | None = None

    def __post_init__(self) -> None:
        self._lock = threading.Lock()

    @classmethod
    def load(
        cls,
        model_path: str | Path,
        adapter_path: str | Path | None = None,
        dtype: str = "float32",
        max_pixels: int | None = None,
        device: str = "auto",
    ) -> QwenVL:
        """Load from local directories only (never the hub). `dtype` is float32, bfloat16,
        float16 or auto; `device` is auto (CUDA if available, else CPU), cpu, cuda, cuda:1...

        `max_pixels` None takes the adapter's own (the one it was trained with, from its
        `lora_metrics.json`), so it sees the image-token counts it learnt on.
        """
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        import torch
        from transformers import AutoModelForImageTextToText, AutoTokenizer

        if dtype not in _DTYPES:
            raise VLMError(f"unknown dtype {dtype!r}; known: {', '.join(_DTYPES)}")
        model_path = Path(model_path)
        _check_model_dir(model_path)
        adapter = None if adapter_path is None else Path(adapter_path).resolve()
        report = {} if adapter is None else _check_adapter_dir(adapter)
        max_pixels = _adapter_pixels(adapter, report, max_pixels)
        trained_on = report.get("base_config_sha256")
        if trained_on and trained_on != config_digest(model_path):
            log.warning(
                "adapter %s was trained on a base whose config.json differs from %s's",
                adapter,
                model_path,
            )
        torch_dtype = dtype if dtype == "auto" else getattr(torch, dtype)
        tokenizer = AutoTokenizer.from_pretrained(str(model_path), local_files_only=True)
        image_processor = load_image_processor(model_path, max_pixels)
        model = AutoModelForImageTextToText.from_pretrained(
            str(model_path), dtype=torch_dtype, local_files_only=True
        )
        model.to(resolve_device(device))
        if adapter is not None:
            from peft import PeftModel

            try:  # a resolved path: PEFT takes a relative one for a hub repo id
                model = PeftModel.from_pretrained(model, str(adapter), is_trainable=False)
            except RuntimeError as exc:
                lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
                mismatch = [ln for ln in lines if ln.startswith("size mismatch")]
                if not mismatch:
                    raise
                raise VLMError(  # torch reports one line per tensor: the first says enough
                    f"adapter {adapter} does not fit the model {model_path}: it was trained "
                    f"for another base ({len(mismatch)} tensors differ in shape, the first: "
                    f"{mismatch[0]})"
                ) from None
        model.eval()
        log.info(
            "loaded VLM %s (adapter %s, dtype %s, device %s, max_pixels %s)",
            model_path,
            adapter,
            dtype,
            next(model.parameters()).device,
            max_pixels,
        )
        return cls(model, tokenizer, image_processor, model_path, adapter)

    def generate_ids(
        self,
        images: list[Image.Image],
        prompt: str,
        system: str | None = None,
        max_new_tokens: int = 32,
    ) -> list[int]:
        """Greedy decoding; the new token ids (end-of-turn included if reached)."""
        import torch

        eos = [self.tokenizer.convert_tokens_to_ids(IM_END)]
        if self.tokenizer.eos_token_id is not None and self.tokenizer.eos_token_id not in eos:
            eos.append(self.tokenizer.eos_token_id)
        pad = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else eos[0]
        # the inputs too: split_special_tokens sets a flag on the shared tokenizer per call
        with self._lock, torch.inference_mode():
            inputs = build_inputs(self.tokenizer, self.image_processor, images, prompt, system)
            first = next(self.model.parameters())
            inputs = {k: v.to(first.device) for k, v in inputs.items()}
            if "pixel_values" in inputs:
                inputs["pixel_values"] = inputs["pixel_values"].to(first.dtype)
            out = self.model.generate(
                **inputs,
                max_new_tokens=max_new_tokens,
                do_sample=False,
                num_beams=1,
                eos_token_id=eos,
                pad_token_id=pad,
                temperature=None,
                top_p=None,
                top_k=None,
            )
        return out[0, inputs["input_ids"].shape[1] :].tolist()

    def generate(
        self,
        images: list[Image.Image],
        prompt: str,
        system: str | None = None,
        max_new_tokens: int = 32,
    ) -> str:
        """Greedy (deterministic) answer text, special tokens stripped, whitespace trimmed."""
        ids = self.generate_ids(images, prompt, system, max_new_tokens)
        return self.tokenizer.decode(ids, skip_special_tokens=True).strip()
