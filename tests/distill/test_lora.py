"""`--kind lora` end to end on the tiny offline Qwen3-VL: loss falls, the adapter reloads with
the same outputs, and the strategy service's hf-lora backend loads and answers with it."""

from __future__ import annotations

import json

from eamp.distill.dataset import load_records, strategy_input
from eamp.distill.train import train_lora_student


def test_lora_student_trains_saves_and_serves(synthetic_dataset, tiny_qwen_dir, tmp_path):
    from services.strategy.backends.base import BackendContext
    from services.strategy.backends.hf_lora import HFLoraBackend, vlm_request
    from services.strategy.config import DEFAULT_PROMPT, StrategySettings
    from services.strategy.prompt import StrategyPrompt
    from shared.vlm.qwen import QwenVL

    # every sample answers "stop", so a few epochs teach the tiny model to say it
    recs = [json.loads(x) for x in (synthetic_dataset / "manifest.jsonl").read_text().splitlines()]
    with open(synthetic_dataset / "manifest.jsonl", "w") as fh:
        for r in recs:
            fh.write(json.dumps({**r, "label": "stop"}) + "\n")

    out = tmp_path / "adapter"
    card = train_lora_student(
        synthetic_dataset,
        tiny_qwen_dir,
        out,
        epochs=3,
        lr=5e-3,
        rank=8,
        alpha=16,
        seed=0,
        threads=1,
        limit=8,
        progress=False,
    )
    assert card["train_loss"][-1] < card["train_loss"][0]
    assert (out / "adapter_config.json").is_file()
    assert all("language_model" in m and "visual" not in m for m in card["adapted_modules"])

    rec = load_records(synthetic_dataset, "heldout")[0]
    inp = strategy_input(synthetic_dataset, rec)
    images, text, system = vlm_request(StrategyPrompt.load(DEFAULT_PROMPT), inp)
    a = QwenVL.load(tiny_qwen_dir, adapter_path=out).generate_ids(images, text, system, 6)
    b = QwenVL.load(tiny_qwen_dir, adapter_path=out).generate_ids(images, text, system, 6)
    base = QwenVL.load(tiny_qwen_dir).generate_ids(images, text, system, 6)
    assert a == b
    assert a != base

    settings = StrategySettings(
        backend="hf-lora", model_path=tiny_qwen_dir, adapter_path=out, bus=False, max_new_tokens=6
    )
    backend = HFLoraBackend(BackendContext(settings=settings))
    try:
        backend.load_sync()
        answer = backend.decide_sync(inp)
        assert answer.strategy.value == "stop"
    finally:
        backend._pool.shutdown(wait=False)

    # the Experiment 1 row of the LoRA student (same code path as real weights)
    from eamp.distill.exp1 import run_exp1
    from eamp.distill.train import train_compact

    ckpt = tmp_path / "student.pt"
    train_compact(synthetic_dataset, ckpt, epochs=1, seed=0, threads=1)
    result = run_exp1(synthetic_dataset, ckpt, hf_model=tiny_qwen_dir, hf_adapter=out, limit=3)
    row = result["rows"][-1]
    assert row["model"] == "hf-lora" and row["n"] == 3
    assert row["sacc"] == 1.0  # every label is "stop" and the adapter learned to say it
    assert row["latency_ms"] > 0


def test_an_untrained_vlm_whose_answers_do_not_parse_still_gets_its_row(
    synthetic_dataset, tiny_qwen_dir, tmp_path
):
    """The randomly initialised model answers garbage: each such answer is an error in its
    row (and a column of its confusion), not the end of Experiment 1."""
    from eamp.distill.exp1 import UNPARSED, confusion, run_exp1
    from eamp.distill.train import train_compact

    ckpt = tmp_path / "student.pt"
    train_compact(synthetic_dataset, ckpt, epochs=1, seed=0, threads=1)
    result = run_exp1(synthetic_dataset, ckpt, hf_model=tiny_qwen_dir, limit=3)
    row = result["rows"][-1]
    assert row["model"] == "hf-base" and row["n"] == 3
    assert row["unparsed"] > 0 and row["sacc"] <= 1 - row["unparsed"] / 3
    table = row["confusion"]
    assert sum(n for y in table.values() for n in y.values()) == 3
    assert sum(y[UNPARSED] for y in table.values()) == row["unparsed"]
    assert UNPARSED not in confusion(["stop"], ["stop"])["stop"]  # the column only when needed


def test_the_cli_passes_its_options_and_the_adapter_keeps_its_image_cap(
    synthetic_dataset, tiny_qwen_dir, tmp_path
):
    """--patience and --max-pixels reach the training; the services then load the adapter
    with the pixel cap it learnt on (its image-token counts), unless told otherwise."""
    from typer.testing import CliRunner

    from eamp.cli import app
    from shared.vlm.qwen import QwenVL

    out = tmp_path / "adapter"
    args = ["train", "student", "--kind", "lora", "--data", str(synthetic_dataset)]
    args += ["--model-path", str(tiny_qwen_dir), "--out", str(out), "--epochs", "1"]
    args += ["--limit", "2", "--threads", "1", "--patience", "1", "--max-pixels", "4096"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    card = json.loads((out / "distill_card.json").read_text())
    assert (card["patience"], card["max_pixels"]) == (1, 4096)
    assert "--patience 1" in card["command"] and card["dataset_content_sha256_16"]
    # the adapter's cap is the one it was trained with; an explicit one wins (with a warning)
    served = QwenVL.load(tiny_qwen_dir, adapter_path=out)
    assert served.image_processor.size["longest_edge"] == 4096
    other = QwenVL.load(tiny_qwen_dir, adapter_path=out, max_pixels=8192)
    assert other.image_processor.size["longest_edge"] == 8192
    assert QwenVL.load(tiny_qwen_dir).image_processor.size["longest_edge"] != 4096


def test_the_student_sees_the_front_frame_only(synthetic_dataset):
    """pi_sem(s | I_t, x_t, P): one image, in training (a dataset record has a 3-frame clip)
    as on the bus (no clip comes); a REST clip is the teacher's."""
    from services.strategy.backends.hf_lora import vlm_request
    from services.strategy.config import DEFAULT_PROMPT
    from services.strategy.prompt import StrategyPrompt

    rec = load_records(synthetic_dataset, "train")[0]
    inp = strategy_input(synthetic_dataset, rec)
    assert len(inp.clip) == 3
    images, _, _ = vlm_request(StrategyPrompt.load(DEFAULT_PROMPT), inp)
    assert images == [inp.image.image]
