"""The compact student pi_sem (image + state -> distribution over S), pure torch.

The state vector is the ego state, the event kind the trigger named in its description
(one-hot; all zero when it names none) and the nearest tracked objects ahead in the ego
frame: what a VLM reads from the prompt and the picture, in numbers.

Shared by the ``compact`` backend and the distillation trainer so that serving and training
can never disagree about the input preprocessing:

- :func:`preprocess` / :func:`preprocess_batch` turn (PIL image, EgoState, ObjectList,
  description) into tensors;
- :class:`StudentNet` maps them to logits over :data:`shared.messages.STRATEGIES` (in order);
- :func:`train_student` minimises the NLL of eq. 13 (cross-entropy), seeded, with a
  validation-loss early stop;
- :func:`save_checkpoint` / :func:`load_checkpoint` write and read one self-describing file
  (config + class order + weights + free-form JSON metadata), loaded with ``weights_only``.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from PIL import Image
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from torch import nn

from services.strategy.descriptions import EVENT_KINDS, event_kind_of
from shared.files import replacing
from shared.messages import STRATEGIES, EgoState, ObjectClass, ObjectList, Strategy
from shared.torchfile import load_weights_only

CHECKPOINT_FORMAT = "eamp.student"
CHECKPOINT_VERSION = 3  # 3: member count (ensembles) and relative object features
READABLE_VERSIONS = (2, 3)
CLASSES: tuple[str, ...] = tuple(s.value for s in STRATEGIES)

# name -> (EgoState attribute, scale): features are attribute / scale, clipped to +-5.
EGO_FEATURES: dict[str, tuple[str, float]] = {
    "speed": ("speed_mps", 10.0),
    "accel": ("accel_mps2", 5.0),
    "steer": ("steer_rad", 0.5),
}
_MEAN, _STD = 0.5, 0.25
OBJECT_CLASSES: tuple[str, ...] = tuple(c.value for c in ObjectClass)
# per object slot: class one-hot, confidence, x, y, vx, vy (ego frame), length, width, present
OBJECT_FEATURES = len(OBJECT_CLASSES) + 8
# with ``relative_features``, six more per slot (before ``present``): bumper gap, lateral
# clearance, closing speed, lateral approach speed, longitudinal time to collision, width
RELATIVE_FEATURES = 6
TTC_CAP_S = 10.0
AHEAD_M, BEHIND_M, SIDE_M = 45.0, 5.0, 12.0


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or incompatible; the message says which."""


class StudentConfig(BaseModel):
    """Architecture and preprocessing of one student; stored inside every checkpoint."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    version: Literal[2] = 2
    image_width: int = Field(default=96, ge=16, le=512)
    image_height: int = Field(default=72, ge=16, le=512)
    channels: tuple[int, int, int] = (16, 32, 64)
    grid_hw: tuple[int, int] = Field(
        default=(1, 2),
        description="spatial grid kept for the head; a coarse one (left/right halves) "
        "overfits the 2000 training images less than a fine one",
    )
    hidden: int = Field(default=64, ge=4)
    ego_features: tuple[str, ...] = tuple(EGO_FEATURES)
    event_kind: bool = Field(default=True, description="one-hot event kind from the description")
    object_slots: int = Field(default=8, ge=0, le=32, description="nearest objects kept")
    state_hidden: int = Field(default=64, ge=4)
    object_encoder: Literal["flat", "set"] = Field(
        default="set",
        description="flat: the slots concatenated into the state MLP; set: one shared MLP per "
        "slot, max- and mean-pooled over the filled ones (order-free)",
    )
    relative_features: bool = Field(
        default=True,
        description="add per-object quantities relative to the ego (bumper gap, lateral "
        "clearance, closing speed, approach speed, TTC, fine-scaled width): the differences "
        "the rules of the road are written in, which a small net learns poorly from "
        "absolute numbers",
    )
    dropout: float = Field(default=0.1, ge=0.0, lt=1.0)


# --- preprocessing ------------------------------------------------------------------------
def image_array(image: Image.Image, config: StudentConfig) -> np.ndarray:
    """RGB, resized (bilinear) to the config's size, normalised, channels first, float32."""
    img = image.convert("RGB")
    if img.size != (config.image_width, config.image_height):
        img = img.resize((config.image_width, config.image_height), Image.Resampling.BILINEAR)
    arr = np.asarray(img, dtype=np.float32) / 255.0
    return ((arr - _MEAN) / _STD).transpose(2, 0, 1).copy()


def _bounded(values: Sequence[float]) -> np.ndarray:
    """Features in [-5, 5] as float32, a non-finite one as 0 (NaN) or the bound: bounded
    before the cast, so a value beyond float32's range is the bound, not an overflow."""
    arr = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0, posinf=5.0, neginf=-5.0)
    return np.clip(arr, -5.0, 5.0).astype(np.float32)


def ego_array(ego: EgoState, config: StudentConfig) -> np.ndarray:
    """The ego features named in the config, scaled; non-finite values become 0."""
    out = []
    for name in config.ego_features:
        attr, scale = EGO_FEATURES[name]
        out.append(float(getattr(ego, attr)) / scale)
    return _bounded(out)


def kind_array(description: str) -> np.ndarray:
    out = np.zeros(len(EVENT_KINDS), dtype=np.float32)
    kind = event_kind_of(description)
    if kind is not None:
        out[EVENT_KINDS.index(kind)] = 1.0
    return out


def object_features(config: StudentConfig | bool) -> int:
    """Features per object slot under ``config`` (or with relative features on/off)."""
    relative = config if isinstance(config, bool) else config.relative_features
    return OBJECT_FEATURES + (RELATIVE_FEATURES if relative else 0)


def relative_features(
    ego: EgoState, x: float, y: float, vx: float, vy: float, length: float, width: float
) -> tuple[float, ...]:
    """(gap, lateral clearance, closing speed, approach speed, TTC, width) of one object in
    the ego frame, scaled:

    - the bumper-to-bumper gap ahead, ``x - (ego length + length) / 2``: positive when the
      object is wholly ahead, negative once the bodies overlap lengthwise or it is behind
      (one continuous value; /2.5 m, so it resolves the near field finely and clips at
      12.5 m; ``x / 20`` in the slot carries farther distances);
    - the free lateral room between the two bodies (negative: they overlap sideways);
    - how fast the gap ahead closes (ego speed minus the object's);
    - how fast the object moves towards the ego's line;
    - gap / closing speed for an object wholly ahead (capped; the cap when the gap opens,
      the bodies overlap or the object is behind);
    - the width, unscaled (the teacher's 1 m nudge rule sits in a narrow band of it)."""
    reach = (ego.length_m + length) / 2.0
    gap = x - reach
    clearance = abs(y) - (ego.width_m + width) / 2.0
    closing = ego.speed_mps - vx
    approach = -math.copysign(1.0, y) * vy if abs(y) > 1e-6 else 0.0
    ttc = TTC_CAP_S
    if gap > 0.0 and closing > 0.1:
        ttc = min(TTC_CAP_S, gap / closing)
    return gap / 2.5, clearance / 1.0, closing / 2.0, approach / 1.0, ttc / TTC_CAP_S, width


def object_array(
    objects: ObjectList | None, ego: EgoState, slots: int, relative: bool = False
) -> np.ndarray:
    """The ``slots`` nearest objects within the window ahead, ego frame (x forward, y left),
    nearest first, zero-padded; a slot's last feature says whether it is filled. With
    ``relative``, :func:`relative_features` come before that flag."""
    out = np.zeros((slots, object_features(relative)), dtype=np.float32)
    if objects is None or slots == 0:
        return out.reshape(-1)
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    rows = []
    for o in objects.objects:
        dx, dy = o.x_m - ego.x_m, o.y_m - ego.y_m
        x, y = c * dx + s * dy, -s * dx + c * dy
        if not (-BEHIND_M <= x <= AHEAD_M and abs(y) <= SIDE_M):
            continue
        vx, vy = c * o.vx_mps + s * o.vy_mps, -s * o.vx_mps + c * o.vy_mps
        rows.append((math.hypot(x, y), o.id, o, x, y, vx, vy))
    rows.sort(key=lambda r: (r[0], r[1]))
    n_cls = len(OBJECT_CLASSES)
    for i, (_, _, o, x, y, vx, vy) in enumerate(rows[:slots]):
        out[i, OBJECT_CLASSES.index(o.cls.value)] = 1.0
        row = [
            o.confidence,
            x / 20.0,
            y / 4.0,
            vx / 10.0,
            vy / 3.0,
            o.length_m / 5.0,
            o.width_m / 3.0,
        ]
        if relative:
            row.extend(relative_features(ego, x, y, vx, vy, o.length_m, o.width_m))
        out[i, n_cls:] = _bounded((*row, 1.0))
    return out.reshape(-1)


def state_array(
    ego: EgoState, config: StudentConfig, objects: ObjectList | None = None, description: str = ""
) -> np.ndarray:
    """Ego features, then the event kind one-hot, then the object slots (as configured)."""
    parts = [ego_array(ego, config)]
    if config.event_kind:
        parts.append(kind_array(description))
    if config.object_slots:
        parts.append(object_array(objects, ego, config.object_slots, config.relative_features))
    return np.concatenate(parts)


def kind_slice(config: StudentConfig) -> slice | None:
    """Where the event-kind one-hot sits in the state vector (None: not part of it)."""
    if not config.event_kind:
        return None
    start = len(config.ego_features)
    return slice(start, start + len(EVENT_KINDS))


def state_size(config: StudentConfig) -> int:
    return (
        len(config.ego_features)
        + (len(EVENT_KINDS) if config.event_kind else 0)
        + config.object_slots * object_features(config)
    )


def preprocess(
    image: Image.Image,
    ego: EgoState,
    config: StudentConfig | None = None,
    *,
    objects: ObjectList | None = None,
    description: str = "",
) -> tuple[torch.Tensor, torch.Tensor]:
    """One sample: (image [3, H, W], state [E]) float32 tensors."""
    config = config or StudentConfig()
    return (
        torch.from_numpy(image_array(image, config)),
        torch.from_numpy(state_array(ego, config, objects, description)),
    )


def preprocess_batch(
    images: Sequence[Image.Image],
    egos: Sequence[EgoState],
    config: StudentConfig | None = None,
    *,
    objects: Sequence[ObjectList | None] | None = None,
    descriptions: Sequence[str] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch: (images [B, 3, H, W], state [B, E])."""
    config = config or StudentConfig()
    n = len(images)
    objects = list(objects) if objects is not None else [None] * n
    descriptions = list(descriptions) if descriptions is not None else [""] * n
    if not (len(egos) == len(objects) == len(descriptions) == n):
        raise ValueError(
            f"{n} images, {len(egos)} ego states, {len(objects)} object lists and "
            f"{len(descriptions)} descriptions: one of each per sample"
        )
    imgs = np.stack([image_array(i, config) for i in images])
    state = np.stack(
        [state_array(e, config, o, d) for e, o, d in zip(egos, objects, descriptions, strict=True)]
    )
    return torch.from_numpy(imgs), torch.from_numpy(state)


# --- model ---------------------------------------------------------------------------------
class _Distribution(nn.Module):
    """``forward`` gives logits (or log-probabilities); ``predict_proba`` their softmax."""

    @torch.inference_mode()
    def predict_proba(self, images: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """pi_sem(s | I, x) for a batch, in eval mode."""
        was_training = self.training
        self.eval()
        try:
            return torch.softmax(self(images, ego), dim=1)
        finally:
            self.train(was_training)


class StudentNet(_Distribution):
    """Three strided conv blocks, a coarse spatial grid (keeps *where* things are), and an
    MLP over the state vector (ego, event kind, objects)."""

    def __init__(self, config: StudentConfig | None = None) -> None:
        super().__init__()
        self.config = config or StudentConfig()
        c1, c2, c3 = self.config.channels
        gh, gw = self.config.grid_hw
        self.features = nn.Sequential(
            nn.Conv2d(3, c1, 5, stride=2, padding=2),
            nn.BatchNorm2d(c1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.BatchNorm2d(c2),
            nn.ReLU(inplace=True),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1),
            nn.BatchNorm2d(c3),
            nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d((gh, gw)),
            nn.Flatten(),
        )
        sh = self.config.state_hidden
        self.set_objects = self.config.object_encoder == "set" and self.config.object_slots > 0
        n_state = state_size(self.config)
        if self.set_objects:
            oh = sh // 2
            n_obj = object_features(self.config)
            self.n_flat = n_state - self.config.object_slots * n_obj
            self.per_object = nn.Sequential(
                nn.Linear(n_obj, oh),
                nn.ReLU(inplace=True),
                nn.Linear(oh, oh),
                nn.ReLU(inplace=True),
            )
            n_state = self.n_flat + 2 * oh
        self.ego = nn.Sequential(
            nn.Linear(n_state, sh),
            nn.ReLU(inplace=True),
            nn.Linear(sh, sh),
            nn.ReLU(inplace=True),
        )
        self.head = nn.Sequential(
            nn.Dropout(self.config.dropout),
            nn.Linear(c3 * gh * gw + sh, self.config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(self.config.hidden, len(CLASSES)),
        )

    def forward(self, images: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """Logits [B, |S|] in the order of :data:`CLASSES`."""
        return self.head(torch.cat([self.features(images), self.ego(self._state(ego))], dim=1))

    def _state(self, state: torch.Tensor) -> torch.Tensor:
        if not self.set_objects:
            return state
        flat = state[:, : self.n_flat]
        slots = state[:, self.n_flat :].reshape(len(state), self.config.object_slots, -1)
        mask = slots[:, :, -1:]  # 1 for a filled slot
        enc = self.per_object(slots) * mask
        pooled_max = enc.max(dim=1).values  # encodings are >= 0, so empty slots never win
        pooled_mean = enc.sum(dim=1) / mask.sum(dim=1).clamp(min=1.0)
        return torch.cat([flat, pooled_max, pooled_mean], dim=1)


class StudentEnsemble(_Distribution):
    """Members trained from different seeds on the same data; pi_sem is their mean.

    ``forward`` returns log(mean of the members' probabilities), so it drops in wherever a
    :class:`StudentNet`'s logits go (softmax, cross-entropy, argmax). A few members average
    out what a single small net learns by chance from 2000 samples."""

    def __init__(self, nets: Sequence[StudentNet]) -> None:
        """An ensemble holding ``nets`` (one shared config) as they are."""
        super().__init__()
        if not nets:
            raise ValueError("an ensemble needs at least one member")
        if len({n.config for n in nets}) != 1:
            raise ValueError("ensemble members must share one StudentConfig")
        self.config = nets[0].config
        self.members = nn.ModuleList(nets)

    @classmethod
    def fresh(cls, config: StudentConfig, members: int) -> StudentEnsemble:
        """``members`` untrained nets (to load weights into)."""
        if members < 1:
            raise ValueError(f"an ensemble needs at least one member, got {members}")
        return cls([StudentNet(config) for _ in range(members)])

    def forward(self, images: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        logp = torch.stack([torch.log_softmax(m(images, ego), dim=1) for m in self.members])
        return torch.logsumexp(logp, dim=0) - math.log(len(self.members))


Student = StudentNet | StudentEnsemble


def predict(
    model: Student,
    images: Sequence[Image.Image],
    egos: Sequence[EgoState],
    batch_size: int = 256,
    *,
    objects: Sequence[ObjectList | None] | None = None,
    descriptions: Sequence[str] | None = None,
) -> list[dict[Strategy, float]]:
    """pi_sem(. | I, x) for many samples (evaluation, Experiment 1), in input order."""
    out: list[dict[Strategy, float]] = []
    n = len(images)
    objects = list(objects) if objects is not None else [None] * n
    descriptions = list(descriptions) if descriptions is not None else [""] * n
    for i in range(0, n, batch_size):
        j = i + batch_size
        x, e = preprocess_batch(
            images[i:j],
            egos[i:j],
            model.config,
            objects=objects[i:j],
            descriptions=descriptions[i:j],
        )
        out.extend(distribution(row) for row in model.predict_proba(x, e))
    return out


def distribution(probs: torch.Tensor) -> dict[Strategy, float]:
    """One row of probabilities as {strategy: p}."""
    return {Strategy(c): float(p) for c, p in zip(CLASSES, probs.tolist(), strict=True)}


# --- checkpoints ---------------------------------------------------------------------------
@dataclass
class LoadedStudent:
    model: Student
    config: StudentConfig
    meta: dict[str, Any]
    path: Path

    @cached_property
    def weights_digest(self) -> str:
        """See :func:`weights_digest`."""
        return weights_digest(self.model)

    @cached_property
    def inference(self) -> nn.Module:
        """The same student as one network (:mod:`services.strategy.fused`), 4-5 times
        faster on one thread: what serving, Experiment 1 and on-policy builds run."""
        from services.strategy.fused import fuse  # (fused builds on this module)

        return fuse(self.model)


def _stored(model: Student) -> Student:
    """What a checkpoint holds: a one-member ensemble is stored as its net."""
    if isinstance(model, StudentEnsemble) and len(model.members) == 1:
        return model.members[0]
    return model


def weights_digest(model: Student) -> str:
    """sha256 (first 16 hex) of the stored weights: tensor names, dtypes, shapes and values.

    The file's digest also covers the card (wall times, ``--out``), so two identical
    trainings differ there; they share this one, which is how a rebuild is checked."""
    h = hashlib.sha256()
    for name, t in sorted(_stored(model).state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}\n".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def save_checkpoint(path: str | Path, model: Student, meta: dict[str, Any] | None = None) -> Path:
    """Write config, class order, member count, weights and JSON-serialisable ``meta`` to
    one file (a :class:`StudentNet` is stored as one member, and so is a one-member
    ensemble: it is that net)."""
    model = _stored(model)
    meta = dict(meta or {})
    try:
        json.dumps(meta)
    except TypeError as exc:
        raise ValueError(f"checkpoint meta must be JSON-serialisable: {exc}") from exc
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "config": model.config.model_dump(mode="json"),
        "classes": list(CLASSES),
        "members": len(model.members) if isinstance(model, StudentEnsemble) else 1,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta_json": json.dumps(meta, sort_keys=True),
    }
    with replacing(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | Path) -> LoadedStudent:
    """Read a checkpoint written by :func:`save_checkpoint`; the model is in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no student checkpoint at {path}")
    payload = load_weights_only(path, CheckpointError)
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an EAMP student checkpoint")
    if payload.get("format_version") not in READABLE_VERSIONS:
        raise CheckpointError(
            f"{path}: checkpoint format {payload.get('format_version')}, this code reads "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    if tuple(payload.get("classes", ())) != CLASSES:
        raise CheckpointError(
            f"{path}: trained for strategies {payload.get('classes')}, "
            f"this code has {list(CLASSES)}"
        )
    try:
        raw = dict(payload["config"])
        if payload["format_version"] == 2:  # before relative features existed
            raw.setdefault("relative_features", False)
        config = StudentConfig.model_validate(raw)
    except (ValidationError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad student config ({exc})") from exc
    members = payload.get("members", 1)
    if not isinstance(members, int) or members < 1:
        raise CheckpointError(f"{path}: bad member count {members!r}")
    model: Student = StudentNet(config) if members == 1 else StudentEnsemble.fresh(config, members)
    try:
        model.load_state_dict(payload["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the config ({exc})") from exc
    model.eval()
    return LoadedStudent(model, config, json.loads(payload.get("meta_json", "{}")), path)


# --- training ------------------------------------------------------------------------------
@dataclass(frozen=True)
class StudentSample:
    """One verified training example (I, x, s) of D_pv."""

    image: Image.Image
    ego: EgoState
    strategy: Strategy
    objects: ObjectList | None = None
    description: str = ""


@dataclass
class EpochStats:
    epoch: int
    train_loss: float
    val_loss: float | None
    val_acc: float | None


@dataclass
class TrainResult:
    model: StudentNet
    history: list[EpochStats] = field(default_factory=list)
    best_epoch: int = 0
    best_val_loss: float | None = None


def _tensors(samples: Sequence[StudentSample], config: StudentConfig):
    imgs, ego = preprocess_batch(
        [s.image for s in samples],
        [s.ego for s in samples],
        config,
        objects=[s.objects for s in samples],
        descriptions=[s.description for s in samples],
    )
    labels = torch.tensor([CLASSES.index(Strategy(s.strategy).value) for s in samples])
    return imgs, ego, labels


def evaluate(
    model: Student, samples: Sequence[StudentSample], batch_size: int = 256
) -> tuple[float, float]:
    """(mean NLL, accuracy) of ``model`` on ``samples``."""
    imgs, ego, labels = _tensors(samples, model.config)
    return _evaluate_tensors(model, imgs, ego, labels, batch_size)


def _evaluate_tensors(model, imgs, ego, labels, batch_size) -> tuple[float, float]:
    model.eval()
    total, correct = 0.0, 0
    with torch.inference_mode():
        for i in range(0, len(labels), batch_size):
            logits = model(imgs[i : i + batch_size], ego[i : i + batch_size])
            y = labels[i : i + batch_size]
            total += float(nn.functional.cross_entropy(logits, y, reduction="sum"))
            correct += int((logits.argmax(1) == y).sum())
    return total / len(labels), correct / len(labels)


def train_student(
    samples: Sequence[StudentSample],
    *,
    val_samples: Sequence[StudentSample] | None = None,
    config: StudentConfig | None = None,
    epochs: int = 30,
    batch_size: int = 32,
    lr: float = 3e-3,
    weight_decay: float = 1e-4,
    patience: int = 5,
    seed: int = 0,
    threads: int = 1,
    max_steps: int | None = None,
    kind_dropout: float = 0.0,
    progress: Callable[[EpochStats], None] | None = None,
) -> TrainResult:
    """Fit a fresh :class:`StudentNet` by NLL (eq. 13), seeded; best-val weights are kept.

    ``kind_dropout``: each training sample's event kind is hidden with this probability (per
    sample and epoch, from the seeded generator), so the student also decides when a trigger
    names no kind (PCS, OCP) or the wrong one, instead of reading "no kind" as a calm scene.

    With ``val_samples`` training stops after ``patience`` epochs without a lower validation
    loss and the best epoch's weights are returned; without, the last weights are. The same
    samples and seed give the same weights (single-threaded CPU).
    """
    if not samples:
        raise ValueError("train_student needs at least one sample")
    if not 0.0 <= kind_dropout < 1.0:
        raise ValueError(f"kind_dropout must be in [0, 1), got {kind_dropout}")
    config = config or StudentConfig()
    hide = kind_slice(config) if kind_dropout > 0 else None
    old_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads))
    try:
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        model = StudentNet(config)
        imgs, ego, labels = _tensors(samples, config)
        val = _tensors(val_samples, config) if val_samples else None
        opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
        result = TrainResult(model=model)
        best_state: dict[str, torch.Tensor] | None = None
        bad_epochs, steps = 0, 0
        for epoch in range(epochs):
            model.train()
            order = torch.randperm(len(labels), generator=gen)
            total = 0.0
            for i in range(0, len(order), batch_size):
                idx = order[i : i + batch_size]
                if len(idx) < 2 and len(order) >= 2:
                    continue  # batch norm needs two samples
                state = ego[idx]
                if hide is not None:
                    state = state.clone()
                    drop = torch.rand(len(idx), generator=gen) < kind_dropout
                    state[drop, hide] = 0.0
                loss = nn.functional.cross_entropy(model(imgs[idx], state), labels[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
                steps += 1
                if max_steps is not None and steps >= max_steps:
                    break
            stats = EpochStats(epoch, total / len(labels), None, None)
            if val is not None:
                stats.val_loss, stats.val_acc = _evaluate_tensors(model, *val, 256)
            result.history.append(stats)
            if progress is not None:
                progress(stats)
            if stats.val_loss is not None and math.isfinite(stats.val_loss):
                if result.best_val_loss is None or stats.val_loss < result.best_val_loss:
                    result.best_val_loss, result.best_epoch, bad_epochs = stats.val_loss, epoch, 0
                    best_state = {k: v.clone() for k, v in model.state_dict().items()}
                else:
                    bad_epochs += 1
                    if bad_epochs >= patience:
                        break
            else:
                result.best_epoch = epoch
            if max_steps is not None and steps >= max_steps:
                break
        if best_state is not None:
            model.load_state_dict(best_state)
        model.eval()
        return result
    finally:
        torch.set_num_threads(old_threads)
