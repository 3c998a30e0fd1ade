"""What a structure asks of an IK solver: random chains of 3–8 joints (``training/structures.py``), each solved
from random starts by the numerical loops a policy shared across joints would stand on.

    python experiments/structure_floor.py [--structures 4] [--targets 200] [--seed 0] [--out docs/results/structures]

For each joint count, ``--structures`` random chains, straight at rest; for each, ``--targets`` reachable targets
(tip poses of random joint vectors inside the limits) from random starts inside the limits, counted within
0.01 mm and 0.01°:

- **the Newton loop**: the shipped model's loop (``service/data/policy.onnx``'s formulation: the residual step, policy
  steps of 0.5 rad / 10 mm, the adaptive step, the stall stop) with no correction, the Newton action copied: what a
  residual policy gets before it has learned anything (for Table I, 4 steps median, 100 %);
- **the shared model's Newton loop**: the same with the shared model's Newton action (``training/configs/shared.json``:
  a joint that a limit holds left out of the step, the active set, and a damping of 0.05), no restarts;
- **Gauss-Newton**: the compiled bounded Gauss-Newton peer from the same start (single start, 100 iterations).

Not a solver the service runs: the floor and the difficulty of the structure distribution, measured
before any shared policy is trained. Writes ``structure_floor.md``.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from service.core.kinematics import Instrument
from service.solvers.gauss_newton import GaussNewtonSolver
from service.solvers.onnx_policy import OnnxPolicy
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance
from training.config import load_config
from training.structures import JOINT_COUNTS, random_structure, rest_axes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--structures", type=int, default=4, help="random chains per joint count")
    parser.add_argument("--targets", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("experiments/results/structures"))
    args = parser.parse_args()
    form = OnnxPolicy.load(None, Instrument.default()).formulation
    shared = replace(load_config("shared").formulation.with_tolerance(form.goal_size_mm, form.goal_rot_deg),
                     restarts=0)
    tol = Tolerance(0.01, 0.01)
    rng = np.random.default_rng(args.seed)
    rows = [f"Random chains straight at rest (`training/structures.py`, seed {args.seed}), {args.targets} reachable "
            "targets each from random starts, within 0.01 mm and 0.01°.", "",
            "Joints at rest: `I` insertion, `Rb` a rolling joint (a bend), `Vb` a revolute bend, `Vr` a revolute "
            "roll about the instrument's axis.", "",
            "| joints | chain | Newton loop: reached | steps median / p95 | shared model's Newton loop: reached | "
            "steps median / p95 | Gauss-Newton: reached |",
            "|---|---|---|---|---|---|---|"]
    for n in JOINT_COUNTS:
        for k in range(args.structures):
            inst = Instrument(random_structure(rng, n, name=f"random-{n}-{k}"))

            def copy_newton(obs: np.ndarray, dof: int = inst.dof) -> np.ndarray:
                return np.zeros((obs.shape[0], dof))  # the residual step's correction: none

            loops = [PolicySolver(copy_newton, f, inst, "newton-loop", polish=None) for f in (form, shared)]
            gn = GaussNewtonSolver(inst)
            targets, starts = inst.fk(inst.random_q(rng, args.targets)), inst.random_q(rng, args.targets)
            cells = []
            for loop in loops:
                ours = [loop.solve(targets[i], starts[i], tol) for i in range(args.targets)]
                steps = [r.steps for r in ours if r.status == "reached"] or [0]
                cells.append(f"{100 * np.mean([r.status == 'reached' for r in ours]):.1f} % | "
                             f"{np.median(steps):.0f} / {np.percentile(steps, 95):.0f}")
            theirs = [gn.solve(targets[i], starts[i], tol) for i in range(args.targets)]
            gn_reached = float(np.mean([r.status == "reached" for r in theirs]))
            code = {"insertion": "I", "bend": "b", "roll": "r"}
            axes = " ".join(("R" if kind == "rolling" else "" if kind == "prismatic" else "V") + code[axis]
                            for kind, axis in zip(inst.joint_types, rest_axes(inst) or [], strict=True))
            rows.append(f"| {n} | {axes} | {cells[0]} | {cells[1]} | {100 * gn_reached:.1f} % |")
            print(rows[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "structure_floor.md").write_text("\n".join(rows) + "\n")
    print(f"wrote {args.out / 'structure_floor.md'}")


if __name__ == "__main__":
    main()
