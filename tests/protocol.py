"""Targets for the loop's equivalence tests, shared by their modules."""

from __future__ import annotations

import numpy as np

from service.core.formulation import ABSENT_MEANS, Formulation
from service.core.kinematics import Instrument


def mixed_targets(instrument: Instrument, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` target poses ``(n, 4, 4)``, half reachable, half from joints scaled past the limits by up to 25 %
    (the paper's protocol, a wider scale), and random starts ``(n, J)`` inside the limits."""
    rng = np.random.default_rng(seed)
    q = instrument.random_q(rng, n)
    q[n // 2:] *= rng.uniform(1.0, 1.25, size=(n - n // 2, 1))
    return instrument.fk(q), instrument.random_q(rng, n)


def earlier_formulation(**changes: object) -> Formulation:
    """A formulation over the defaults it had before they became the shipped model's (``ABSENT_MEANS``: the paper's
    0.05 rad step, no residual, the hypot measure), with the ``descent`` observation: the base these tests' variants
    are written against, so that each names only the option it is about."""
    return Formulation(**{**ABSENT_MEANS, "observation": "descent", **changes})  # type: ignore[arg-type]
