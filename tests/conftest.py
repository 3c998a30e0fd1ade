"""Shared fixtures: the shipped instrument, reference data, and seeded generators.

The suite's own endo-ik home (``ENDO_IK_HOME``, a temporary folder): the local demo that every service started
with no Zenoh configuration serves, and whose users the tests' clients are (:func:`service.tools.spawn.client_config`),
made once for the session; the user's own ``~/.config/endo-ik`` is never touched.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from service.core.kinematics import Instrument
from service.edge.wire import Workspace
from service.solvers.policy import PolicySolver

DATA = Path(__file__).parent / "data"


def pytest_configure(config: pytest.Config) -> None:
    from service.edge.site import HOME_ENV, local_site

    home = Path(tempfile.mkdtemp(prefix="endo-ik-home-"))
    os.environ[HOME_ENV] = str(home)
    config.stash[_HOME] = home
    local_site(home)


def pytest_unconfigure(config: pytest.Config) -> None:
    home = config.stash.get(_HOME, None)
    if home is not None:
        shutil.rmtree(home, ignore_errors=True)


_HOME = pytest.StashKey[Path]()


@pytest.fixture(scope="session")
def instrument() -> Instrument:
    return Instrument.default()


@pytest.fixture(scope="module")
def shipped_solver() -> PolicySolver:
    """The shipped pose model on Table I, as the service loads it (its goal models beside it)."""
    return PolicySolver.load()


@pytest.fixture(scope="module")
def table_workspace() -> Workspace:
    """Where the decoder accepts targets for Table I."""
    return Workspace.of(Instrument.default())


@pytest.fixture(scope="session")
def golden() -> tuple[np.ndarray, np.ndarray]:
    """``(q (n, 5), T (n, 4, 4))`` of tests/data/fk_golden.json, the reference cases of docs/kinematics.md."""
    cases = json.loads((DATA / "fk_golden.json").read_text())
    return np.array([c["q"] for c in cases]), np.array([c["T"] for c in cases])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)
