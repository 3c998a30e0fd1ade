"""How few steps a policy of the fast preset could take: the loop driven by the Newton action it observes.

    python experiments/newton_copy_bound.py [--targets 500] [--seed 5]

The shipped model (``service/data/policy.onnx``) observes the damped Gauss-Newton step as the action that
would take it (the ``newton`` observation). Here the same loop, step and reach check run with that action
copied (and the gain at 1; a residual step's correction at 0) in place of the actor: the step count a policy
that learned to copy it exactly would reach, beside the model's own on the same reachable targets and random
starts. Not a solver the
service runs: a bound for the residual-step lever (docs/performance.md).
"""

from __future__ import annotations

import argparse

import numpy as np

from service.core.kinematics import Instrument
from service.solvers.onnx_policy import OnnxPolicy, shipped_model_path
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=int, default=500)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    inst = Instrument.default()
    path = shipped_model_path()
    model = OnnxPolicy.load(path, inst)
    form, dof = model.formulation, inst.dof

    def copy_newton(obs: np.ndarray) -> np.ndarray:
        action = np.ones((obs.shape[0], dof + int(form.gain_action)))
        action[:, :dof] = 0.0 if form.newton_residual else obs[:, 2 * dof + 12: 3 * dof + 12]
        return action

    copier = PolicySolver(copy_newton, form, inst, "newton-copy")
    fast = PolicySolver.load(path, inst, goal_models=())
    rng = np.random.default_rng(args.seed)
    targets, starts = inst.fk(inst.random_q(rng, args.targets)), inst.random_q(rng, args.targets)
    rows = []
    for name, solver in (("the shipped model", fast), ("its Newton action, copied", copier)):
        results = [solver.solve(targets[i], starts[i], Tolerance(0.01, 0.01)) for i in range(args.targets)]
        steps = np.array([r.steps for r in results])
        reached = np.mean([r.status == "reached" for r in results])
        rows.append(f"| {name} | {100 * reached:.2f} % | {np.median(steps):.0f} / {np.percentile(steps, 95):.0f} |")
    print(f"{args.targets} reachable targets (seed {args.seed}), random starts, tolerance 0.01 mm and 0.01°\n")
    print("| driven by | reached | steps median / p95 |\n|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
