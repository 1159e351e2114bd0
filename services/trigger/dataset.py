"""Gate training data: clips rendered by the world simulator, labelled from ground truth.

Each episode runs a scenario/seed with the scripted driver. Clips are taken on the same
evaluation grid the service uses (every ``period_ticks``, 3 frames ``stride_ticks`` apart,
JPEG-encoded and decoded exactly as on the bus), at a per-episode random phase. A clip at
time t is positive for kind k when an anomaly of kind k is active: onset <= t <= end +
``POS_AFTER_END_S``; clips between that and end + ``IGNORE_AFTER_END_S`` carry no loss
(the metrics tolerate a trigger there), everything else is negative. Pure apart from
driving the in-process simulator.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from services.trigger.clip import ClipBuilder, decode_frame
from services.trigger.driver import DriverConfig, ScriptedDriver
from services.trigger.features import clip_inputs
from shared.files import replacing
from shared.messages import EventKind

if TYPE_CHECKING:
    from services.world.sim import World

POS_AFTER_END_S = 1.0
IGNORE_AFTER_END_S = 2.0
KIND_ORDER: tuple[str, ...] = tuple(k.value for k in EventKind)


@dataclass(frozen=True)
class EpisodeSpec:
    scenario: str
    seed: int


@dataclass
class ClipSet:
    """Arrays of N clips plus where each came from."""

    image: np.ndarray  # (N, 9, H, W) uint8
    objects: np.ndarray  # (N, MAX_OBJECTS, OBJ_FEATURES) float32
    mask: np.ndarray  # (N, MAX_OBJECTS) float32
    ego: np.ndarray  # (N, GLOBAL_FEATURES) float32
    labels: np.ndarray  # (N, n_kinds) float32 in {0, 1}
    weight: np.ndarray  # (N, n_kinds) float32: 0 where the label is ignored
    episode: np.ndarray  # (N,) int
    time_s: np.ndarray  # (N,) float
    episodes: list[EpisodeSpec] = field(default_factory=list)
    kinds: tuple[str, ...] = KIND_ORDER

    def __len__(self) -> int:
        return len(self.labels)

    def subset(self, idx: np.ndarray) -> ClipSet:
        return ClipSet(
            self.image[idx],
            self.objects[idx],
            self.mask[idx],
            self.ego[idx],
            self.labels[idx],
            self.weight[idx],
            self.episode[idx],
            self.time_s[idx],
            self.episodes,
            self.kinds,
        )

    def positives(self) -> dict[str, int]:
        return {k: int(self.labels[:, i].sum()) for i, k in enumerate(self.kinds)}

    @staticmethod
    def concat(parts: list[ClipSet]) -> ClipSet:
        eps: list[EpisodeSpec] = []
        episode = []
        for p in parts:
            episode.append(p.episode + len(eps))
            eps += p.episodes
        return ClipSet(
            *(
                np.concatenate([getattr(p, a) for p in parts])
                for a in ("image", "objects", "mask", "ego", "labels", "weight")
            ),
            np.concatenate(episode),
            np.concatenate([p.time_s for p in parts]),
            eps,
            parts[0].kinds,
        )


def scripted_episode(spec: EpisodeSpec) -> tuple[World, ScriptedDriver, np.random.Generator]:
    """The world of ``spec``, its scripted driver and the generator that drew the driver's
    speed (drawn on: the clip phase of the training data comes next), as the gate's training
    data and its benchmark both drive it."""
    from services.world.sim import World

    world = World.from_scenario(spec.scenario, spec.seed)
    rng = np.random.default_rng([spec.seed, 7411])
    driver = ScriptedDriver(world.route(), DriverConfig(speed_scale=float(rng.uniform(0.6, 1.0))))
    return world, driver, rng


def period_ticks(rate_hz: float, dt_s: float) -> int:
    """Ticks between evaluations of :class:`services.trigger.schedule.EvalSchedule`."""
    return max(1, math.ceil((1.0 / rate_hz - 1e-6) / dt_s - 1e-9))


def label_clip(
    t: float, anomalies: Iterable[tuple[str, float, float]], kinds: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """(labels, weights) of a clip at time ``t`` from (kind, onset_s, end_s) records."""
    lab = np.zeros(len(kinds), dtype=np.float32)
    w = np.ones(len(kinds), dtype=np.float32)
    for kind, onset, end in anomalies:
        if kind not in kinds:
            continue
        i = kinds.index(kind)
        if onset <= t <= end + POS_AFTER_END_S:
            lab[i] = 1.0
        elif end + POS_AFTER_END_S < t <= end + IGNORE_AFTER_END_S and lab[i] == 0:
            w[i] = 0.0
    w[lab > 0] = 1.0
    return lab, w


def render_episode(
    spec: EpisodeSpec,
    *,
    rate_hz: float = 3.0,
    stride_ticks: int = 3,
    max_time_s: float = 45.0,
    width: int = 320,
    height: int = 240,
    kinds: tuple[str, ...] = KIND_ORDER,
) -> ClipSet:
    """Drive one episode and return its clips (deterministic in scenario and seed)."""
    world, driver, rng = scripted_episode(spec)
    period = period_ticks(rate_hz, world.dt_s)
    phase = int(rng.integers(0, period))
    need = {(phase - i * stride_ticks) % period for i in range(3)}
    builder = ClipBuilder(stride_ticks)
    rows: list[tuple[float, dict[str, np.ndarray]]] = []
    while not world.done and world.time_s < max_time_s:
        k = world.tick
        ego, objs = world.ego_state(), world.perceive()
        builder.add_ego(ego)
        builder.add_objects(objs)
        if k % period in need:
            builder.add_frame(decode_frame(world.camera_frame(width, height)))
        if k % period == phase and k >= 2 * stride_ticks:
            clip = builder.clip(k, world.time_s)
            assert clip is not None
            rows.append((world.time_s, clip_inputs(clip)))
        world.step(*driver.act(ego, objs))
    end = world.time_s
    records = [
        (a.kind.value, a.onset_s, a.end_s if a.end_s is not None else end)
        for a in world.anomalies
        if a.onset_s is not None
    ]
    labs = [label_clip(t, records, kinds) for t, _ in rows]
    n = len(rows)
    if n == 0:
        raise RuntimeError(f"{spec.scenario} seed {spec.seed}: episode produced no clips")
    return ClipSet(
        image=np.stack([np.round(r["image"] * 255).astype(np.uint8) for _, r in rows]),
        objects=np.stack([r["objects"] for _, r in rows]),
        mask=np.stack([r["mask"] for _, r in rows]),
        ego=np.stack([r["ego"] for _, r in rows]),
        labels=np.stack([lab for lab, _ in labs]),
        weight=np.stack([w for _, w in labs]),
        episode=np.zeros(n, dtype=np.int64),
        time_s=np.array([t for t, _ in rows]),
        episodes=[spec],
        kinds=kinds,
    )


def _cache_path(cache_dir: Path, spec: EpisodeSpec, kw: dict[str, object]) -> Path:
    tag = "-".join(f"{k}{kw[k]}" for k in sorted(kw))
    return cache_dir / f"{spec.scenario}-{spec.seed}-{tag}.npz"


def _save(path: Path, cs: ClipSet) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # (a file object: given a path not ending in .npz, numpy would add one)
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(
            fh,
            image=cs.image,
            objects=cs.objects,
            mask=cs.mask,
            ego=cs.ego,
            labels=cs.labels,
            weight=cs.weight,
            time_s=cs.time_s,
            kinds=np.array(cs.kinds),
        )


def _load(path: Path, spec: EpisodeSpec) -> ClipSet:
    z = np.load(path)
    n = len(z["labels"])
    return ClipSet(
        z["image"],
        z["objects"],
        z["mask"],
        z["ego"],
        z["labels"],
        z["weight"],
        np.zeros(n, dtype=np.int64),
        z["time_s"],
        [spec],
        tuple(str(k) for k in z["kinds"]),
    )


def render_clips(
    specs: list[EpisodeSpec],
    progress: Callable[[EpisodeSpec], None] | None = None,
    cache_dir: Path | None = None,
    **kw: object,
) -> ClipSet:
    """Render (or load from ``cache_dir``, keyed by scenario, seed and options) episodes.

    The cache is a convenience for iterating; it does not notice a changed simulator, so
    clear it when the world changes.
    """
    parts = []
    for spec in specs:
        path = _cache_path(cache_dir, spec, kw) if cache_dir is not None else None
        if path is not None and path.is_file():
            parts.append(_load(path, spec))
        else:
            cs = render_episode(spec, **kw)  # type: ignore[arg-type]
            if path is not None:
                _save(path, cs)
            parts.append(cs)
        if progress is not None:
            progress(spec)
    return ClipSet.concat(parts)
