"""What the unreachable half's best effort can be: the policy and DLS beside the exact constrained optimum.

    python scripts/best_effort_frontier.py [--targets 600] [--weights 0.3,0.2,0.1745,0.15,0.12] \
        [--out docs/results/best_effort_frontier.md]

On the scaled half of the paper's protocol (seed 1, the first ``--targets`` of them), each target is
solved by the shipped policy, the policy with its opt-in polish and DLS from the protocol's start;
then bounded least squares (scipy ``least_squares``, the joint limits as bounds) minimizes
``hypot(e_p / w, e_r)`` (mm, degrees: ``w`` mm weigh as much as 1°) from three places: the policy's
answer, DLS's answer and the start. If the three agree, the best effort has one optimum per
weighting (no basin to escape); and if no weighting's optimum is at or below DLS in all four figures
(position and orientation, median and p95), then converging to an optimum, however well, cannot meet
that goal: the figures trade against each other.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from tqdm import tqdm

from service.fused import PolishConfig
from service.kinematics import Array, Instrument, pose_error
from service.solver import DLSSolver, PolicySolver
from training.evaluate import make_targets


def optimum(inst: Instrument, base2target: Array, q0: Array, w_mm_per_deg: float) -> tuple[float, float]:
    """Position (mm) and orientation (°) error of the bounded least-squares optimum from ``q0``."""
    weight = np.array([1 / w_mm_per_deg] * 3 + [np.degrees(1.0)] * 3)

    def residual(q: Array) -> Array:
        return pose_error(inst.fk_batch(q[None]), base2target)[0] * weight

    x0 = np.clip(q0, inst.lower + 1e-9, inst.upper - 1e-9)
    e = least_squares(residual, x0, bounds=(inst.lower, inst.upper), method="trf", x_scale="jac", max_nfev=300).fun
    e = e / weight
    return float(np.linalg.norm(e[:3])), float(np.degrees(np.linalg.norm(e[3:])))


def figures(pairs: list[tuple[float, float]]) -> tuple[float, float, float, float]:
    a = np.asarray(pairs)
    return (float(np.median(a[:, 0])), float(np.percentile(a[:, 0], 95)),
            float(np.median(a[:, 1])), float(np.percentile(a[:, 1], 95)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=600)
    parser.add_argument("--weights", default="0.3,0.2,0.1745,0.15,0.12", help="w, mm per degree")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    inst = Instrument.default()
    policy, dls = PolicySolver.load(), DLSSolver(inst)
    polished = PolicySolver.load(polish=PolishConfig())
    protocol = make_targets(inst, 10_000, seed=1)
    rows = np.flatnonzero(protocol.half == "scaled")[: args.targets]
    weights = [float(w) for w in args.weights.split(",")]
    runs: dict[str, list[tuple[float, float]]] = {"policy": [], "policy+polish": [], "dls": []}
    for i in tqdm(rows, desc="targets"):
        T, q0 = protocol.base2targets[i], protocol.q_starts[i]
        p, d = policy.solve(T, q0), dls.solve(T, q0)
        runs["policy"].append((p.position_error_mm, p.orientation_error_deg))
        runs["dls"].append((d.position_error_mm, d.orientation_error_deg))
        b = polished.solve(T, q0)
        runs["policy+polish"].append((b.position_error_mm, b.orientation_error_deg))
        for w in weights:
            for where, q in (("policy's answer", p.q), ("DLS's answer", d.q), ("the start", q0)):
                runs.setdefault(f"optimum at {w:g} mm/° from {where}", []).append(optimum(inst, T, q, w))
    dls_fig = figures(runs["dls"])
    lines = [f"Best efforts on the first {len(rows)} targets of the scaled half (paper's protocol, seed 1). "
             "DLS weighs 10 mm/rad = 0.1745 mm/°; the shipped policy ranks its path at 0.2 mm/°.", "",
             "| solver | pos. median mm | pos. p95 mm | orient. median ° | orient. p95 ° | at or below DLS in | "
             "error at 10 mm/rad median / p95 mm |",
             "|---|---|---|---|---|---|---|"]
    for name, pairs in runs.items():
        fig = figures(pairs)
        better = sum(f <= g for f, g in zip(fig, dls_fig, strict=True))
        a = np.asarray(pairs)
        weighted = np.hypot(a[:, 0], 10.0 * np.radians(a[:, 1]))  # DLS's own weighting
        lines.append(f"| {name} | {fig[0]:.3f} | {fig[1]:.2f} | {fig[2]:.3f} | {fig[3]:.2f} | {better} of 4 | "
                     f"{np.median(weighted):.3f} / {np.percentile(weighted, 95):.2f} |")
    a, b = (np.hypot(x[:, 0], 10.0 * np.radians(x[:, 1])) for x in (np.asarray(runs["policy+polish"]),
                                                                     np.asarray(runs["dls"])))
    lines += ["", f"policy+polish at or below DLS in the error at 10 mm/rad on {int(np.sum(a <= b + 1e-9))} "
              f"of {len(rows)} targets."]
    table = "\n".join(lines) + "\n"
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)


if __name__ == "__main__":
    main()
