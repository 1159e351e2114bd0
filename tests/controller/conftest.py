"""One SemanticMPC (real FATROP solver) shared by the controller tests of a module."""

from __future__ import annotations

import pytest

from services.controller.smpc import SemanticMPC


@pytest.fixture(scope="session")
def mpc() -> SemanticMPC:
    return SemanticMPC()
