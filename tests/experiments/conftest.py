"""Fixtures of the experiment tests: model files for every method, stacks on the test router.

The shipped checkpoints are used when they exist; otherwise a seeded, untrained gate and
student (real torch models of the shipped architectures) stand in, so the closed loop is
exercised with every method even before the models are trained. Nothing here asserts how
good a model is.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from eamp.experiments.methods import get_method, model_paths
from eamp.experiments.stack import Stack


@pytest.fixture(scope="session")
def model_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """EAMP_* variables that point the trigger and the strategy at usable checkpoints."""
    import torch

    gate, student = model_paths({})
    env: dict[str, str] = {}
    d = tmp_path_factory.mktemp("models")
    if not gate.is_file():
        from services.trigger.model import GateNet, ModelConfig
        from services.trigger.train import save_checkpoint

        torch.manual_seed(0)
        save_checkpoint(GateNet(ModelConfig()), d / "gate.pt", {"untrained": True})
        env["EAMP_TRIGGER_CHECKPOINT"] = str(d / "gate.pt")
    if not student.is_file():
        from services.strategy.student import StudentConfig, StudentNet, save_checkpoint

        torch.manual_seed(0)
        save_checkpoint(d / "student.pt", StudentNet(StudentConfig()), {"name": "untrained"})
        env["EAMP_STRATEGY_CHECKPOINT_PATH"] = str(d / "student.pt")
    return env


@pytest.fixture
def make_stack(
    router_endpoint: str, model_env: dict[str, str], tmp_path: Path
) -> Iterator[callable]:
    """``make_stack(method)``: a started Stack on the session router; closed after the test."""
    made: list[Stack] = []

    def make(
        method: str,
        latency_profile: str = "paper",
        world_server: bool = False,
        env: dict[str, str] | None = None,
    ) -> Stack:
        st = Stack(
            router_endpoint,
            get_method(method),
            latency_profile,
            log_dir=tmp_path / f"logs-{len(made)}",
            extra_env={**model_env, **(env or {})},
            world_server=world_server,
        )
        made.append(st)
        st.start()
        return st

    yield make
    for st in made:
        st.close()
