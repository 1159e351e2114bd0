"""A tiny randomly initialised Qwen3-VL, built offline, laid out on disk exactly like real weights.

Tests and CI cannot download Qwen3-VL-2B/8B, so every VLM code path (gate, strategy, LoRA) is
exercised end to end on this ~0.31 M-parameter model instead. The directory it writes holds
`config.json`, `model.safetensors`, `generation_config.json`, `tokenizer.json`,
`tokenizer_config.json` and `preprocessor_config.json`, the same files a real checkpoint has.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from transformers import Qwen2Tokenizer

#: Special tokens, in id order right after the byte-level BPE vocabulary.
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

#: Image processor settings: patch 16 and merge 2 as Qwen3-VL; pixels capped so frames stay cheap.
TINY_PATCH_SIZE = 16
TINY_MERGE_SIZE = 2
TINY_TEMPORAL_PATCH_SIZE = 2
TINY_MIN_PIXELS = 32 * 32
TINY_MAX_PIXELS = 256 * 256

_BPE_VOCAB_SIZE = 640
TINY_LM_HEAD_STD = 0.3

# A small corpus covering the characters and words of the project's prompts and answers
# (gate bits and descriptions, strategy names, JSON), so the tokenizer stays compact.
_CORPUS: tuple[str, ...] = (
    "You are the driving assistant of a delivery robot. Look at the three camera frames.",
    "Is any agent behaving anomalously? Answer with 1 or 0, then a short description.",
    "Answer in JSON with the fields trigger, description, strategy, confidence, rationale.",
    '{"trigger": 1, "description": "a pedestrian is jaywalking across the road"}',
    '{"trigger": 0, "description": ""}',
    '{"strategy": "yield", "confidence": 0.9, "rationale": "pedestrian crossing ahead"}',
    "1: pedestrian jaywalking. 0: nothing unusual. 1: cyclist cut-in from the right lane.",
    "1: lead vehicle braking hard. 1: unknown static obstacle in the lane.",
    "cruise follow yield nudge overtake stop",
    "Strategies: cruise, follow, yield, nudge, overtake, stop. Pick exactly one.",
    "ego speed_mps=5.2 yaw_rad=0.01 x_m=12.5 y_m=-3.0 lane=1 route remaining 120 m.",
    "The two-wheeler cuts in; the truck ahead brakes to a stop; a scooter passes on the left.",
    "ABCDEFGHIJKLMNOPQRSTUVWXYZ abcdefghijklmnopqrstuvwxyz 0123456789",
    "!\"#$%&'()*+,-./:;<=>?@[\\]^_`{|}~ \n\t",
    "system user assistant image video frame clip anomaly trigger description strategy",
)


def _train_bpe() -> tuple[dict[str, int], list[tuple[str, str]]]:
    """Byte-level BPE trained on the built-in corpus; deterministic (single-threaded trainer)."""
    import json

    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=_BPE_VOCAB_SIZE,
        min_frequency=1,
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=[],
    )
    tok.train_from_iterator(list(_CORPUS) * 4, trainer=trainer)
    model = json.loads(tok.to_str())["model"]
    vocab: dict[str, int] = dict(model["vocab"])
    merges = [tuple(m.split(" ", 1)) if isinstance(m, str) else tuple(m) for m in model["merges"]]
    return vocab, [(a, b) for a, b in merges]


def build_tiny_tokenizer() -> Qwen2Tokenizer:
    """A `Qwen2Tokenizer` with a locally trained byte-level BPE and the Qwen special tokens."""
    from transformers import AddedToken, Qwen2Tokenizer

    vocab, merges = _train_bpe()
    tokenizer = Qwen2Tokenizer(
        vocab=vocab,
        merges=merges,
        unk_token=None,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
    )
    tokenizer.add_special_tokens(
        {
            "additional_special_tokens": [
                AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS
            ]
        }
    )
    tokenizer.eos_token = "<|im_end|>"
    tokenizer.pad_token = "<|endoftext|>"
    return tokenizer


def build_tiny_qwen3_vl(out_dir: Path, seed: int = 0) -> Path:
    """Build and save the tiny Qwen3-VL into `out_dir` (created); the same seed gives the same
    weights. Returns `out_dir`, loadable with `QwenVL.load(out_dir)` like a real checkpoint."""
    import torch
    from transformers import GenerationConfig, Qwen2VLImageProcessorPil
    from transformers.models.qwen3_vl import (
        Qwen3VLConfig,
        Qwen3VLForConditionalGeneration,
    )

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tiny_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    vocab_size = len(tokenizer)

    config = Qwen3VLConfig(
        text_config={
            "vocab_size": vocab_size,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "max_position_embeddings": 4096,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 1e4,
                "mrope_section": [4, 2, 2],
                "mrope_interleaved": True,
            },
            "pad_token_id": ids["<|endoftext|>"],
            "bos_token_id": None,
            "eos_token_id": ids["<|im_end|>"],
        },
        vision_config={
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "out_hidden_size": 64,
            "patch_size": TINY_PATCH_SIZE,
            "spatial_merge_size": TINY_MERGE_SIZE,
            "temporal_patch_size": TINY_TEMPORAL_PATCH_SIZE,
            "num_position_embeddings": 256,
            "deepstack_visual_indexes": [0, 1],
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )
    config.pad_token_id = ids["<|endoftext|>"]
    config.eos_token_id = ids["<|im_end|>"]

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen3VLForConditionalGeneration(config)
        # With hidden 64 and the default init (std 0.02) the output logits span about +-1, so
        # no adapter could ever make an answer likely; a wider head keeps it trainable.
        with torch.no_grad():
            model.lm_head.weight.normal_(0.0, TINY_LM_HEAD_STD)
    model.eval()
    model.generation_config = GenerationConfig(
        eos_token_id=[ids["<|im_end|>"], ids["<|endoftext|>"]],
        pad_token_id=ids["<|endoftext|>"],
        do_sample=False,
    )
    model.save_pretrained(out_dir)
    tokenizer.save_pretrained(out_dir)
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=TINY_PATCH_SIZE,
        temporal_patch_size=TINY_TEMPORAL_PATCH_SIZE,
        merge_size=TINY_MERGE_SIZE,
        min_pixels=TINY_MIN_PIXELS,
        max_pixels=TINY_MAX_PIXELS,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )
    image_processor.save_pretrained(out_dir)
    return out_dir


#: Answers of `tiny_samples`, keyed by the colour of the object drawn in the frame.
TINY_COLOUR_ANSWERS: dict[str, str] = {"red": "stop", "green": "cruise", "blue": "yield"}
_COLOURS = {"red": (220, 30, 30), "green": (30, 200, 40), "blue": (30, 60, 220)}


def tiny_samples(
    n: int = 6, seed: int = 0, images_per_sample: int = 1, size: tuple[int, int] = (128, 96)
) -> list:
    """`n` seeded `VLSample`s for smoke-training: grey frames with one coloured box whose colour
    decides the answer (see TINY_COLOUR_ANSWERS), so there is something learnable."""
    import numpy as np
    from PIL import Image

    from shared.vlm.lora import VLSample

    rng = np.random.default_rng(seed)
    names = list(TINY_COLOUR_ANSWERS)
    width, height = size
    samples = []
    for i in range(n):
        colour = names[i % len(names)]
        frames = []
        for _ in range(images_per_sample):
            arr = np.full((height, width, 3), 128, dtype=np.uint8)
            arr += rng.integers(0, 12, arr.shape, dtype=np.uint8)
            x0 = int(rng.integers(0, width // 2))
            y0 = int(rng.integers(0, height // 2))
            arr[y0 : y0 + height // 3, x0 : x0 + width // 3] = _COLOURS[colour]
            frames.append(Image.fromarray(arr, "RGB"))
        samples.append(
            VLSample(
                images=frames,
                prompt="Strategies: cruise, follow, yield, nudge, overtake, stop. Pick one.",
                answer=TINY_COLOUR_ANSWERS[colour],
                system="You are the driving assistant of a delivery robot.",
            )
        )
    return samples
