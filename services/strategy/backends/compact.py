"""``compact``: the distilled torch student (services/strategy/student.py) from a checkpoint."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from services.strategy.backends import register
from services.strategy.backends.base import (
    BackendAnswer,
    BackendError,
    BackendNotLoadedError,
    StrategyInput,
    ThreadedBackend,
)
from shared.files import file_digest
from shared.messages import Strategy


@register
class CompactBackend(ThreadedBackend):
    name = "compact"
    kind = "student"
    description = (
        "small torch student: image + ego state + event kind + tracked objects -> "
        "distribution over S"
    )

    def load_sync(self) -> None:
        import torch

        from services.strategy import student

        torch.set_num_threads(self.ctx.settings.torch_threads)
        path = self.ctx.settings.checkpoint_path
        try:
            self.loaded_student = student.load_checkpoint(path)
        except student.CheckpointError as exc:
            raise BackendNotLoadedError(
                f"no student is loaded: {exc}. Train one (`eamp train student --kind compact`) "
                "or set EAMP_STRATEGY_CHECKPOINT_PATH"
            ) from exc
        _ = self.loaded_student.inference  # built now, not on the first question
        meta = self.loaded_student.meta
        # the card's name says what it was trained on; the file digest tells two students
        # trained on the same data apart (the README names students by it)
        sha = file_digest(path)
        self.model_name = f"{meta.get('name', f'student:{Path(path).name}')}@{sha}"
        self._student = student

    def status(self) -> dict[str, Any]:
        out = super().status()
        if self.loaded:  # (a rebuilt student is compared by this, not by the file digest)
            out["weights_sha256_16"] = self.loaded_student.weights_digest
        return out

    def decide_sync(self, inp: StrategyInput) -> BackendAnswer:
        st = self._student
        loaded = self.loaded_student
        img, ego = st.preprocess(
            inp.image.image,
            inp.ego,
            loaded.config,
            objects=inp.objects,
            description=inp.description,
        )
        probs = loaded.inference.predict_proba(img[None], ego[None])[0]
        dist = st.distribution(probs)
        if not all(math.isfinite(p) for p in dist.values()):
            raise BackendError("student produced non-finite probabilities")
        best: Strategy = max(dist, key=lambda s: dist[s])
        top = sorted(dist.items(), key=lambda kv: -kv[1])[:3]
        rationale = "student: " + ", ".join(f"p({s.value})={p:.2f}" for s, p in top)
        return BackendAnswer(
            strategy=best,
            confidence=min(1.0, max(0.0, dist[best])),
            rationale=rationale,
            model=self.model_name,
            probabilities={s.value: round(p, 6) for s, p in dist.items()},
        )
