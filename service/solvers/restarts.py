"""Where a solver tries again: a best effort's restarts (a pose that ends as a best effort is solved again from
other starts, and the first that reaches, or else the best, is the answer). The policy's (``formulation.restarts``)
and the Gauss-Newton peer's (``GaussNewtonConfig.pose_restarts``) run from the same starts."""

from __future__ import annotations

import numpy as np

from service.core.kinematics import Instrument
from service.core.types import Array

RESTART_SEED = 0  # the restarts' starts: the same for every request (a solve is a function of its request)


def restart_starts(instrument: Instrument, count: int) -> Array:
    """The starts a best effort's ``count`` restarts run from, ``(count, J)`` (``formulation.restarts``, or the
    Gauss-Newton peer's ``pose_restarts``): uniform inside the limits, drawn from ``RESTART_SEED``, the same for
    every request to the instrument."""
    return instrument.random_q(np.random.default_rng(RESTART_SEED), count)
