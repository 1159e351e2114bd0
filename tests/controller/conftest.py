"""One SemanticMPC (real FATROP solver) shared by the controller tests of a module."""

from __future__ import annotations

import pytest

from services.controller.smpc import SemanticMPC


@pytest.fixture(scope="session")
def mpc() -> SemanticMPC:
    mpc = SemanticMPC()
    mpc.time_budget_ms = None  # behaviour tests must not depend on the machine's load
    return mpc
