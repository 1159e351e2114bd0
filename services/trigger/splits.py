"""Which scenarios and seeds the gate trains, validates and is benchmarked on.

Seed ranges never overlap: training uses seeds below 500, validation (early stopping)
500-999, the benchmark 1000 and up. Each seed redraws the scenario's randomised ranges
(positions, speeds, trigger distances, layouts of the ``keyframes`` mix), so the held-out
episodes are layouts and timings the model has not seen.
"""

from __future__ import annotations

from services.trigger.dataset import EpisodeSpec

TRAIN_SEED0 = 0
VAL_SEED0 = 500
TEST_SEED0 = 1000
SCENARIOS: tuple[str, ...] = (
    "keyframes",
    "logistics-easy",
    "logistics-medium",
    "logistics-hard",
    "highway-brake",
)


def available(scenarios: tuple[str, ...] = SCENARIOS) -> list[str]:
    from services.world.scenarios import list_scenarios

    known = set(list_scenarios())
    return [s for s in scenarios if s in known]


def episodes(
    split: str, per_scenario: int, scenarios: list[str] | None = None, keyframes_factor: int = 2
) -> list[EpisodeSpec]:
    """``per_scenario`` seeds of each scenario (``keyframes`` gets ``keyframes_factor``x)."""
    seed0 = {"train": TRAIN_SEED0, "val": VAL_SEED0, "test": TEST_SEED0}[split]
    out = []
    for name in scenarios if scenarios is not None else available():
        n = per_scenario * (keyframes_factor if name == "keyframes" else 1)
        if split != "test" and seed0 + n > {"train": VAL_SEED0, "val": TEST_SEED0}[split]:
            raise ValueError(f"too many {split} seeds for {name}: {n}")
        out += [EpisodeSpec(name, seed0 + i) for i in range(n)]
    return out
