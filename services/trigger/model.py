"""The compact gate network: a tiny CNN on the stacked clip plus a deep-set over objects.

The image branch sees the 3 frames stacked as 9 channels (motion shows as differences
between channels). The object branch embeds each tracked object with a shared MLP and
pools (max and mean) over objects, so it is invariant to their order and count. The head
outputs one logit per event kind (multi-label), which is what makes the counted kinds
configurable at run time without retraining. Imports torch: only loaded by the compact
backend and the training command.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from services.trigger.features import GLOBAL_FEATURES, OBJ_FEATURES
from shared.messages import EventKind

KINDS: tuple[EventKind, ...] = tuple(EventKind)


class ModelConfig(BaseModel):
    """The gate's shape, stored in its checkpoint: validated when one is loaded, so a
    checkpoint of another shape is refused with the field that does not fit."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    use_image: bool = True
    use_objects: bool = True
    image_channels: int = Field(16, ge=1)
    object_hidden: int = Field(64, ge=1)
    head_hidden: int = Field(64, ge=1)
    kinds: tuple[str, ...] = tuple(k.value for k in KINDS)

    def to_dict(self) -> dict[str, object]:
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> ModelConfig:
        return cls.model_validate(d)


class GateNet(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.image_channels
        width = GLOBAL_FEATURES
        if cfg.use_image:
            self.cnn = nn.Sequential(
                nn.Conv2d(9, c, 5, stride=2, padding=2),
                nn.ReLU(),
                nn.Conv2d(c, 2 * c, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.AdaptiveMaxPool2d(1),
                nn.Flatten(),
            )
            width += 2 * c
        if cfg.use_objects:
            h = cfg.object_hidden
            self.obj = nn.Sequential(
                nn.Linear(OBJ_FEATURES, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU()
            )
            width += 2 * h
        self.head = nn.Sequential(
            nn.Linear(width, cfg.head_hidden),
            nn.ReLU(),
            nn.Dropout(0.1),
            nn.Linear(cfg.head_hidden, len(cfg.kinds)),
        )

    def forward(
        self, image: torch.Tensor, objects: torch.Tensor, mask: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        parts = [ego]
        if self.cfg.use_image:
            parts.append(self.cnn(image))
        if self.cfg.use_objects:
            e = self.obj(objects)  # (B, N, H)
            m = mask.unsqueeze(-1)
            neg = torch.finfo(e.dtype).min
            emax = torch.where(m > 0, e, torch.full_like(e, neg)).amax(dim=1)
            emax = torch.where(mask.sum(1, keepdim=True) > 0, emax, torch.zeros_like(emax))
            emean = (e * m).sum(1) / m.sum(1).clamp(min=1.0)
            parts += [emax, emean]
        return self.head(torch.cat(parts, dim=1))
