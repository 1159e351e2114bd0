"""``compact``: the embedded gate, a small torch model on the clip (and tracked objects).

The model outputs one probability per event kind; the bit is 1 when any *configured*
kind (``EAMP_TRIGGER_KINDS``) exceeds the threshold. That kind list plays the role the
prompt plays for a VLM. Inference runs in a worker thread, off the event loop.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.trigger.backends.base import GateBackend, GateResult
from services.trigger.clip import Clip
from services.trigger.features import clip_inputs
from shared.messages import EventKind
from shared.torchfile import load_weights_only

if TYPE_CHECKING:
    import torch

    from services.trigger.model import GateNet, ModelConfig
    from services.trigger.settings import TriggerSettings

CHECKPOINT_FORMAT = "eamp-compact-gate/1"


class CheckpointError(ValueError):
    pass


def load_checkpoint(path: Path) -> tuple[GateNet, ModelConfig, dict[str, Any]]:
    """(GateNet in eval mode, its ModelConfig, the checkpoint dict) from ``path``."""
    from services.trigger.model import GateNet, ModelConfig

    if not Path(path).is_file():
        raise CheckpointError(
            f"compact gate checkpoint {path} not found; train one with `eamp train gate` "
            "or set EAMP_TRIGGER_CHECKPOINT"
        )
    ckpt = load_weights_only(path, CheckpointError)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    try:
        cfg = ModelConfig.from_dict(ckpt["config"])
        net = GateNet(cfg)
        net.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: config or weights do not fit the gate ({exc})") from exc
    net.eval()
    return net, cfg, ckpt


def stack_inputs(items: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    import torch

    return {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}


class CompactGate(GateBackend):
    name = "compact"

    def __init__(
        self,
        checkpoint: Path,
        kinds: list[EventKind] | None = None,
        threshold: float = 0.5,
        torch_threads: int = 1,
    ) -> None:
        super().__init__()
        import torch

        torch.set_num_threads(torch_threads)
        self.net, self.cfg, self.card = load_checkpoint(checkpoint)
        self.threshold = threshold
        wanted = {k.value for k in (kinds or list(EventKind))}
        missing = wanted - set(self.cfg.kinds)
        if missing:
            raise CheckpointError(
                f"{checkpoint} was not trained for kinds {sorted(missing)}; it knows "
                f"{list(self.cfg.kinds)}"
            )
        self.kind_index = [i for i, k in enumerate(self.cfg.kinds) if k in wanted]
        self.compute_ms: deque[float] = deque(maxlen=100_000)

    @classmethod
    def from_settings(cls, s: TriggerSettings) -> CompactGate:
        return cls(s.checkpoint, list(s.kinds), s.threshold, s.torch_threads)

    def probabilities(self, items: list[dict[str, np.ndarray]]) -> np.ndarray:
        """(B, n_kinds) probabilities for a batch of clip inputs (blocking)."""
        import torch

        with torch.inference_mode():
            logits = self.net(**stack_inputs(items))
        return torch.sigmoid(logits).numpy()

    def judge(self, clip: Clip) -> GateResult:
        """Blocking evaluation of one clip (its compute time goes to ``compute_ms``)."""
        t0 = time.perf_counter()
        try:
            return self._judge(clip)
        finally:
            self.compute_ms.append((time.perf_counter() - t0) * 1000.0)

    def _judge(self, clip: Clip) -> GateResult:
        p = self.probabilities([clip_inputs(clip)])[0]
        sel = p[self.kind_index]
        best = int(np.argmax(sel))
        if sel[best] < self.threshold:
            return GateResult(False, "")
        kind = self.cfg.kinds[self.kind_index[best]]
        return GateResult(True, f"{kind} (p={sel[best]:.2f})")

    async def evaluate(self, clip: Clip) -> GateResult:
        return await asyncio.to_thread(self.judge, clip)
