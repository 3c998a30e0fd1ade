"""Targets for the loop's equivalence tests, shared by their modules."""

from __future__ import annotations

import numpy as np

from service.core.kinematics import Instrument


def mixed_targets(instrument: Instrument, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` target poses ``(n, 4, 4)``, half reachable, half from joints scaled past the limits by up to 25 %
    (the paper's protocol, a wider scale), and random starts ``(n, J)`` inside the limits."""
    rng = np.random.default_rng(seed)
    q = instrument.random_q(rng, n)
    q[n // 2:] *= rng.uniform(1.0, 1.25, size=(n - n // 2, 1))
    return instrument.fk(q), instrument.random_q(rng, n)
