"""What a best effort costs on an instrument the shared model serves, by the number of restarts.

One random chain per joint count (``training/structures.py``, seed 5), 300 targets 25 % beyond reach from random
starts, the shipped shared model as served with each restart count in turn, one process: p50 and p99 of the solve
and its policy steps (all attempts together).

    python scripts/best_effort_cost.py [--counts 5 7 8] [--restarts 16 32]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from service.core.kinematics import Instrument
from service.solvers.onnx_policy import shipped_model_path
from service.solvers.policy import PolicySolver
from training.structures import random_structure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[5, 7, 8])
    ap.add_argument("--restarts", type=int, nargs="+", default=[16, 32])
    ap.add_argument("--targets", type=int, default=300)
    args = ap.parse_args()
    rng = np.random.default_rng(5)
    print("| joints | restarts | p50 ms | p99 ms | steps p50 |\n|---|---|---|---|---|")
    for count in args.counts:
        inst = Instrument(random_structure(rng, count))
        targets = inst.fk(inst.random_q(rng, args.targets))
        targets[:, :3, 3] *= 1.25  # beyond reach: every one a best effort
        starts = inst.random_q(rng, args.targets)
        for restarts in args.restarts:
            solver = PolicySolver.load(shipped_model_path().parent / "policy_shared.onnx", inst, restarts=restarts)
            solver.solve(targets[0], starts[0])  # kernels in
            times, steps = [], []
            for i in range(args.targets):
                t0 = time.perf_counter()
                steps.append(solver.solve(targets[i], starts[i]).steps)
                times.append(time.perf_counter() - t0)
            print(f"| {count} | {restarts} | {1e3 * np.median(times):.2f} | {1e3 * np.percentile(times, 99):.2f} | "
                  f"{np.median(steps):.0f} |", flush=True)


if __name__ == "__main__":
    main()
