"""Where a best effort's restarts start: uniform random (as served) against a scrambled Sobol set, the same count.

Held-out random chains of 6 to 8 joints (``experiments/shared_eval.py``'s draw, seed 1000), 500 reachable targets
each from random starts, the shared model as served (its loop, restarts, finish) with its restart starts drawn
either way; Gauss-Newton with the same restarts beside it. Within 0.01 mm and 0.01°.

    python experiments/restart_starts.py [--counts 6 7 8] [--restarts 16]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.stats import qmc

from service.core.kinematics import Instrument
from service.solvers.gauss_newton import GaussNewtonConfig, GaussNewtonSolver
from service.solvers.onnx_policy import shipped_model_path
from service.solvers.policy import PolicySolver
from service.solvers.restarts import RESTART_SEED
from service.solvers.result import Tolerance
from training.structures import JOINT_COUNTS, random_structure

TOL = Tolerance(0.01, 0.01)


def sobol_starts(inst: Instrument, count: int) -> np.ndarray:
    """``count`` starts inside the limits from a scrambled Sobol sequence (seeded as the served starts are)."""
    u = qmc.Sobol(d=inst.dof, scramble=True, seed=RESTART_SEED).random(count)
    return inst.lower + u * (inst.upper - inst.lower)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[6, 7, 8])
    ap.add_argument("--restarts", type=int, default=16)
    ap.add_argument("--targets", type=int, default=500)
    ap.add_argument("--model", type=Path, default=shipped_model_path().parent / "policy_shared.onnx")
    args = ap.parse_args()
    rng = np.random.default_rng(1000)  # shared_eval's held-out draw: its chains, in its order
    totals: dict[str, list[float]] = {}
    for count in JOINT_COUNTS:
        for k in range(6):
            inst = Instrument(random_structure(rng, count, name=f"held-out-{count}-{k}"))
            q_goal, q_start = inst.random_q(rng, args.targets), inst.random_q(rng, args.targets)  # shared_eval's
            if count not in args.counts:
                continue
            uniform = PolicySolver.load(args.model, inst, restarts=args.restarts)
            sobol = PolicySolver.load(args.model, inst, restarts=args.restarts)
            sobol._restart_starts = sobol_starts(inst, args.restarts)  # the study's one change
            gn = GaussNewtonSolver(inst, GaussNewtonConfig(pose_restarts=args.restarts))
            poses = inst.fk(q_goal)
            row = {}
            for name, solver in (("uniform", uniform), ("sobol", sobol), ("gauss-newton", gn)):
                row[name] = 100.0 * float(np.mean([solver.solve(poses[i], q_start[i], TOL).status == "reached"
                                                   for i in range(args.targets)]))
                totals.setdefault(f"{count}/{name}", []).append(row[name])
            print(f"{count} joints chain {k}: " + ", ".join(f"{n} {v:.1f} %" for n, v in row.items()), flush=True)
    print("\n| joints | uniform starts (served) | Sobol starts | Gauss-Newton, uniform starts |\n|---|---|---|---|")
    for count in args.counts:
        cells = [f"{np.mean(totals[f'{count}/{n}']):.2f} % ({min(totals[f'{count}/{n}']):.1f} %)"
                 for n in ("uniform", "sobol", "gauss-newton")]
        print(f"| {count} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
