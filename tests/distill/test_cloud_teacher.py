"""`--teacher cloud`: the strategy service's teacher backend against a local OpenAI stand-in."""

from __future__ import annotations

import json

from eamp.distill.build import BuildConfig, build_dataset, read_jsonl
from eamp.distill.verify import VerifyConfig

KEY = "sk-test-distill-secret"


def test_cloud_teacher_labels_a_keyframe_and_never_stores_the_key(openai_standin, tmp_path):
    from services.strategy.config import StrategySettings, TeacherSettings
    from tests.support.standins import Reply

    openai_standin.require_key = KEY
    openai_standin.default = Reply.answer(
        json.dumps({"strategy": "follow", "confidence": 0.8, "rationale": "lead ahead"})
    )
    settings = StrategySettings(
        backend="teacher",
        bus=False,
        teacher=TeacherSettings(
            provider="openai", base_url=openai_standin.base_url, model="stand-in", api_key=KEY
        ),
    )
    out = tmp_path / "ds"
    cfg = BuildConfig(
        teacher="cloud", n_train=1, n_heldout=0, train_seed0=22, verify=VerifyConfig(horizon_s=2.0)
    )
    build_dataset(out, cfg, workers=1, teacher_kwargs={"settings": settings})
    rows = read_jsonl(out / "manifest.jsonl") + read_jsonl(out / "rejections.jsonl")
    assert rows[0]["seed"] == 22
    assert rows[0]["teacher_strategy"] == "follow"
    assert rows[0]["teacher_rule"].startswith("cloud:")
    req = openai_standin.requests[0]
    assert req.image_parts == 3  # the 3-frame clip
    for f in out.iterdir():
        if f.is_file():
            assert KEY not in f.read_text(errors="ignore")
