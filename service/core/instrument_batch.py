"""Many instruments of one structure at once: the training environment's, one per environment.

An :class:`InstrumentBatch` stands where the formulation takes an :class:`~service.core.kinematics.Instrument`
(:func:`service.core.policy_step.measure`, ``observe``, ``step``): the same attributes (``dof``,
``joint_types``, ``lower``, ``upper``, ``fk_batch``, ``clamp``), with one row per instrument. Its
kinematics are the compiled kernels' (:func:`service.core.kernels.kinematics.fk_rows`), the numbers the service's
fused loop computes with.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.core.kernels.kinematics import fk_rows
from service.core.kernels.layout import C_ROWS, chain_array
from service.core.kinematics import Array, Instrument


class InstrumentBatch:
    """``N`` instruments of one structure as arrays: row ``i`` is :attr:`instruments` ``[i]``.

    :raises ValueError: when the instruments differ in structure (joint types, base to tip).
    """

    def __init__(self, instruments: Sequence[Instrument]) -> None:
        first = instruments[0]
        self.dof = first.dof
        self.joint_types = first.joint_types
        n = len(instruments)
        self.instruments = list(instruments)
        self.lower = np.empty((n, self.dof))
        self.upper = np.empty((n, self.dof))
        self.chains = np.empty((n, C_ROWS, self.dof))
        for i, inst in enumerate(instruments):
            self.set(i, inst)

    def __len__(self) -> int:
        return len(self.instruments)

    def set(self, i: int, instrument: Instrument) -> None:
        """Row ``i`` becomes ``instrument``."""
        if instrument.joint_types != self.joint_types:
            raise ValueError(f"instrument batch: structure {instrument.joint_types}, expected {self.joint_types}")
        self.instruments[i] = instrument
        self.lower[i], self.upper[i] = instrument.lower, instrument.upper
        self.chains[i] = chain_array(instrument)

    def fk_batch(self, q: Array) -> Array:
        """Tip poses ``(N, 4, 4)`` of ``q`` ``(N, J)``, row by row."""
        return fk_rows(np.ascontiguousarray(q, dtype=np.float64), self.chains)

    def clamp(self, q: Array) -> Array:
        return np.clip(q, self.lower, self.upper)


def kernel_chains(instrument: Instrument | InstrumentBatch) -> Array:
    """The chains the batched kernels take, ``(N or 1, C_ROWS, J)``."""
    if isinstance(instrument, InstrumentBatch):
        return instrument.chains
    return chain_array(instrument)[None]
