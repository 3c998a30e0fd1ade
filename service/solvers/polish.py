"""The polish: bounded damped Gauss-Newton from the policy's answer (:func:`service.core.kernels.polish.polish`); of
best efforts by default (:data:`BEST_EFFORTS`), of reached answers too when asked (``--polish``).

After a reach it takes the answer to ~1e-9 mm; of a best effort, to the bounded optimum of the policy's
own measure (joints held at an active limit, steps halved until it falls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.core.kernels.layout import chain_array
from service.core.kernels.polish import polish
from service.core.kinematics import Array, Instrument


@dataclass(frozen=True)
class PolishConfig:
    """The polish: after a reach (``max_iterations``; 0: none), and of a best effort.

    :param weight_mm_per_rad: mm of position error that weigh as much as 1 rad of orientation error
        in the polish after a reach (DLS's weighting). A best effort is polished in the policy's own
        measure instead (:func:`service.core.policy_step.relative_error`), the one it was trained on.
    :param damping: λ of the damped Gauss-Newton step (mm).
    :param max_iterations: cap after a reach (bounds the added time).
    :param best_effort_iterations: cap for the best effort of a target the policy did not reach, toward
        the bounded optimum (0: best efforts are left as the policy made them).
    :param stop_mm: stop when the position error is below this…
    :param stop_deg: …and the orientation error below this.
    """

    weight_mm_per_rad: float = 10.0
    damping: float = 1e-3
    max_iterations: int = 8
    best_effort_iterations: int = 30
    stop_mm: float = 1e-7
    stop_deg: float = 1e-7


BEST_EFFORTS = PolishConfig(max_iterations=0)
"""The default finish (:meth:`service.solvers.policy.PolicySolver.load`): a reached answer as the policy made it, a
best effort polished to the bounded optimum of the policy's own measure. The shipped model's best efforts stop
early (``stall_steps``) and land near that optimum; the polish takes them the rest of the way in about 60 µs."""


class Polisher:
    """Bounded damped Gauss-Newton from a configuration, each step clamped to the limits."""

    def __init__(self, instrument: Instrument, config: PolishConfig | None = None) -> None:
        self.config = config or PolishConfig()
        self.chain = chain_array(instrument)

    def __call__(self, target2base: Array, q: Array, max_iterations: int | None = None,
                 measure: tuple[float, float] | None = None) -> tuple[Array, int]:
        """The configuration ``q`` ``(J,)`` polished toward ``target2base`` ``(4, 4)``, and the iterations it
        took (at most ``max_iterations``, default the config's cap after a reach).

        :param measure: ``(mm per rad, k)`` of the cost ``‖e_p‖^k + (w·‖e_r‖)^k`` to lower; default
            the config's weighting with ``k = 2`` (weighted least squares, DLS's measure).
        """
        c = self.config
        out = np.array(q, dtype=np.float64)
        cap = c.max_iterations if max_iterations is None else max_iterations
        weight, norm = (c.weight_mm_per_rad, 2.0) if measure is None else measure
        n = polish(out, np.ascontiguousarray(target2base, dtype=np.float64), self.chain, float(weight), float(norm),
                   c.damping, cap, c.stop_mm, math.radians(c.stop_deg))
        return out, int(n)
