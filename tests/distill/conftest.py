"""Fixtures of the distillation tests: a small synthetic dataset in the manifest format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

# colour of a blob in the image -> label; position carries nothing, so only colour matters
COLOURS = {"stop": (220, 30, 30), "cruise": (30, 200, 60), "follow": (40, 60, 220)}


def _write_dataset(root: Path, n_train: int, n_heldout: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    labels = list(COLOURS)
    lines = []
    for split, n, seed0 in (("train", n_train, 0), ("heldout", n_heldout, 1_000_000)):
        for k in range(n):
            label = labels[k % len(labels)]
            sid = f"{split}-{seed0 + k:07d}"
            arr = np.full((72, 96, 3), 90, dtype=np.uint8)
            arr += rng.integers(0, 25, size=arr.shape, dtype=np.uint8)
            x, y = int(rng.integers(5, 60)), int(rng.integers(5, 40))
            arr[y : y + 25, x : x + 30] = COLOURS[label]
            clip = []
            for f in range(3):
                rel = f"images/{sid}_f{f}.jpg"
                Image.fromarray(arr).save(root / rel, quality=90)
                clip.append(rel)
            teacher = label if k % 4 else "cruise"  # an imperfect teacher
            lines.append(
                {
                    "id": sid,
                    "split": split,
                    "seed": seed0 + k,
                    "scenario": "synthetic",
                    "map": "highway" if k % 2 else "urban",
                    "event": "none",
                    "difficulty": ("easy", "medium", "hard")[k % 3],
                    "label": label,
                    "label_source": "teacher" if teacher == label else "best_feasible",
                    "teacher": "privileged",
                    "teacher_strategy": teacher,
                    "teacher_latency_ms": 0.01,
                    "description": "",
                    "front_image": clip[-1],
                    "clip": clip,
                    "ego": {
                        "sim_time_s": 1.0,
                        "tick": 20,
                        "x_m": 0.0,
                        "y_m": 0.0,
                        "yaw_rad": 0.0,
                        "speed_mps": float(rng.uniform(1, 4)),
                    },
                }
            )
    with open(root / "manifest.jsonl", "w", encoding="utf-8") as fh:
        for r in lines:
            fh.write(json.dumps(r) + "\n")
    return root


@pytest.fixture
def synthetic_dataset(tmp_path: Path) -> Path:
    """48 train + 12 held-out samples whose label is the colour of a blob in the image."""
    return _write_dataset(tmp_path / "ds", 48, 12)
