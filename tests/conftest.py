"""Shared fixtures: the shipped instrument, reference data, and seeded generators."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.core.kinematics import Instrument

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def instrument() -> Instrument:
    return Instrument.default()


@pytest.fixture(scope="session")
def golden() -> tuple[np.ndarray, np.ndarray]:
    """``(q (n, 5), T (n, 4, 4))`` of tests/data/fk_golden.json, the reference cases of docs/kinematics.md."""
    cases = json.loads((DATA / "fk_golden.json").read_text())
    return np.array([c["q"] for c in cases]), np.array([c["T"] for c in cases])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)
