"""What the unreachable half's best effort can be: the policy and DLS beside exact constrained optima.

    python experiments/best_effort_frontier.py [--targets 600] [--weights 0.3,0.2,0.1745,0.15] \
        [--out experiments/results/best_effort_frontier.md]

On the scaled half of the paper's protocol (seed 1, the first ``--targets`` of them), each target is
solved by the shipped policy, the policy with its opt-in polish and DLS from the protocol's start;
then bounded least squares (:func:`training.best_effort.best_effort_optimum`, the joint limits as
bounds) minimizes a measure of the two errors from three places: the policy's answer, DLS's answer
and the start. The measures: ``hypot(e_p / w, e_r)`` (mm, degrees: ``w`` mm weigh as much as 1°) for
each ``--weights``, and the shipped model's own (its formulation's ``best_effort_norm`` and
``best_effort_mm_per_deg``). If the three starts agree, a measure has one optimum (no basin to
escape); a measure whose optimum is at or below DLS in all four figures (position and orientation,
median and p95) is one a converging best effort can meet that goal with.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from service.core.formulation import Formulation
from service.core.kinematics import Array, Instrument, pose_error
from service.solvers.dls import DLSSolver
from service.solvers.policy import PolicySolver
from service.solvers.polish import PolishConfig
from service.tools.evaluate import make_targets
from training.best_effort import best_effort_optimum


def optimum(inst: Instrument, target2base: Array, q0: Array, measure: Formulation) -> tuple[float, float]:
    """Position (mm) and orientation (°) error of the bounded optimum of ``measure``'s relative error from ``q0``."""
    q, _ = best_effort_optimum(inst, target2base, q0[None], measure, 1.0, 1.0)
    e = pose_error(inst.fk(q), target2base)
    return float(np.linalg.norm(e[:3])), float(np.degrees(np.linalg.norm(e[3:])))


def figures(pairs: list[tuple[float, float]]) -> tuple[float, float, float, float]:
    a = np.asarray(pairs)
    return (float(np.median(a[:, 0])), float(np.percentile(a[:, 0], 95)),
            float(np.median(a[:, 1])), float(np.percentile(a[:, 1], 95)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=600)
    parser.add_argument("--weights", default="0.3,0.2,0.1745,0.15", help="w of hypot(e_p / w, e_r), mm per degree")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    inst = Instrument.default()
    policy, dls = PolicySolver.load(), DLSSolver(inst)
    polished = PolicySolver.load(polish=PolishConfig())
    protocol = make_targets(inst, 10_000, seed=1)
    rows = np.flatnonzero(protocol.half == "scaled")[: args.targets]
    shipped = policy.formulation
    measures = {f"hypot at {float(w):g} mm/°": Formulation(best_effort_mm_per_deg=float(w))
                for w in args.weights.split(",")}
    measures[f"the policy's own (k = {shipped.best_effort_norm:g}, {shipped.best_effort_mm_per_deg} mm/°)"] = shipped
    runs: dict[str, list[tuple[float, float]]] = {"policy": [], "policy+polish": [], "dls": []}
    for i in tqdm(rows, desc="targets"):
        T, q0 = protocol.targets2base[i], protocol.q_starts[i]
        p, d = policy.solve(T, q0), dls.solve(T, q0)
        runs["policy"].append((p.position_error_mm, p.orientation_error_deg))
        runs["dls"].append((d.position_error_mm, d.orientation_error_deg))
        b = polished.solve(T, q0)
        runs["policy+polish"].append((b.position_error_mm, b.orientation_error_deg))
        for label, form in measures.items():
            for where, q in (("policy's answer", p.q), ("DLS's answer", d.q), ("the start", q0)):
                runs.setdefault(f"optimum of {label} from {where}", []).append(optimum(inst, T, q, form))
    dls_fig = figures(runs["dls"])
    lines = [f"Best efforts on the first {len(rows)} targets of the scaled half (paper's protocol, seed 1). "
             "DLS weighs 10 mm/rad = 0.1745 mm/°; the shipped policy ranks its path by its own measure "
             "(service.formulation.relative_error), `k` the norm's exponent.", "",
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
