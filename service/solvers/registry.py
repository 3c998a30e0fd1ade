"""Solvers by name, as the command line, the evaluation and the benchmark ask for them."""

from __future__ import annotations

from pathlib import Path

from service.core.kinematics import Instrument
from service.solvers.result import Solver

SOLVER_NAMES = ("policy", "policy+polish", "gn", "dls", "lsq")


def build_solvers(names: str, instrument: Instrument, model: Path | None = None) -> list[Solver]:
    """Solvers by comma-separated name: ``policy`` (the shipped model, or ``model``, as the service runs it: best
    efforts finished, :data:`~service.solvers.polish.BEST_EFFORTS`), ``policy+polish`` (reached answers polished too),
    ``gn`` (compiled bounded Gauss-Newton, the numerical peer), ``dls`` (the paper's baseline, numpy),
    ``lsq`` (scipy bounded least squares).

    :raises ValueError: for an unknown name, or none.
    """
    from service.solvers.dls import DLSSolver
    from service.solvers.polish import BEST_EFFORTS, PolishConfig

    wanted = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in wanted if n not in SOLVER_NAMES]
    if unknown:
        raise ValueError(f"--solvers: unknown solver {unknown[0]!r}; expected a comma-separated list of "
                         f"{', '.join(SOLVER_NAMES)}")
    if not wanted:
        raise ValueError("--solvers: expected at least one solver name")
    solvers: list[Solver] = []
    for name in wanted:
        if name == "dls":
            solvers.append(DLSSolver(instrument))
        elif name == "gn":
            from service.solvers.gauss_newton import GaussNewtonSolver

            solvers.append(GaussNewtonSolver(instrument))
        elif name in ("policy", "policy+polish"):
            from service.solvers.acceptance import accept  # as serve chooses: a family, else a measurement

            polish = PolishConfig() if name == "policy+polish" else BEST_EFFORTS
            solvers.append(accept(instrument, model, polish=polish).solver)
        else:  # lsq
            from service.solvers.least_squares import LeastSquaresSolver  # scipy: the eval extra

            solvers.append(LeastSquaresSolver(instrument))
    return solvers
