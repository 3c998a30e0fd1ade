"""Which solution on redundant held-out chains: ``nearest`` and ``smooth`` against their optima, and a teleoperation
stream with ``nearest``.

Chains of 7 and 8 joints drawn by the shared model's structure generator (``training/structures.py``) from
``--seed``, none in its training pool: per joint count the first whose bends are mostly rolling joints and the first
whose bends are mostly revolute. On each, as the service solves (the shipped shared model, its loop, restarts and
finish; Gauss-Newton with the same finish beside it), :func:`service.tools.prefer_eval.evaluate_prefer` for each
preference (``--targets`` reachable poses from starts near them; the optimum by SLSQP on the first ``--reference``).

Then the stream: a smooth path of the instrument at 1 kHz (:func:`service.tools.stream.smooth_path`, ``--stream-s``
seconds), each target solved from the last answer with ``nearest`` and without a preference (``any``); per sample,
the largest range-scaled joint jump between two answers against the path's own largest step there; also on the
chains of each ``--stream-also`` seed (the stream alone). A redundant chain's answers drift along the self-motion:
least motion alone slid one into its limits until it had to jump (0.9 of a range); the limit margin
(:func:`service.core.goals.limit_margin`) was chosen on the streams of seed 2000's chains and is checked on those of
seeds 2001-2003, where it does not remove every jump (the results say which). Each sample over 5× is checked for
whether it was forced (:func:`forced_moves`: every configuration that meets its target lies farther from the
previous answer than 5× the path's step), or the answer moved more than it had to.

The results were made with the defaults (about 7 minutes on two cores).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize
from shared_eval import SHARED, _key, chain_code, training_pool_keys  # this folder's (the script's own on sys.path)

from service.core.kinematics import Instrument
from service.core.types import Prefer
from service.solvers.gauss_newton import GaussNewtonSolver
from service.solvers.onnx_policy import model_info
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance
from service.tools.prefer_eval import evaluate_prefer, feasible, goal_residual, optimum_at, prefer_table
from service.tools.stream import smooth_path
from training.structures import random_structure

TOL = Tolerance(0.01, 0.01)
PREFERS: tuple[Prefer, ...] = ("nearest", "smooth")


def chains(seed: int, pool_keys: set[tuple]) -> list[tuple[str, Instrument]]:
    """``(kind, instrument)``: per joint count (7, 8) a rolling-bend and a revolute-bend dominated held-out chain."""
    rng = np.random.default_rng(seed)
    out = []
    for count in (7, 8):
        wanted = {"rolling bends": None, "revolute bends": None}
        draws = 0
        while any(v is None for v in wanted.values()):
            draws += 1
            desc = random_structure(rng, count, name=f"held-out-{count}-{draws}")
            if _key(desc) in pool_keys:
                continue
            inst = Instrument(desc)
            code = chain_code(inst).split()
            rolling, revolute = code.count("Rb"), code.count("Vb")
            kind = "rolling bends" if rolling > revolute else "revolute bends" if revolute > rolling else None
            if kind is not None and wanted[kind] is None:
                wanted[kind] = inst
        out += [(f"{count} joints, {kind}", inst) for kind, inst in wanted.items() if inst is not None]
    return out


def stream(solver: PolicySolver, seconds: float, seed: int) -> dict[str, Any]:
    """The 1 kHz path solved from each last answer, with ``nearest`` and without."""
    inst = solver.instrument
    path = smooth_path(inst, int(seconds * 1000), 1000.0, seed)
    targets = inst.fk(path)
    scale = inst.upper - inst.lower
    step = np.max(np.abs(np.diff(path, axis=0)) / scale, axis=1)
    out: dict[str, Any] = {"samples": len(path)}
    for prefer in ("nearest", "any"):
        q = path[0].copy()
        answers, reached = [q], 0
        for k in range(1, len(path)):
            r = solver.solve(targets[k], q, TOL, prefer=prefer)
            reached += r.status == "reached"
            q = np.array(r.q)
            answers.append(q)
        jump = np.max(np.abs(np.diff(np.array(answers), axis=0)) / scale, axis=1)
        ratio = jump / np.maximum(step, 1e-12)
        out[prefer] = {"reached": reached / (len(path) - 1), "jump_over_step_max": float(ratio.max()),
                       "jump_over_step_p99": float(np.percentile(ratio, 99)),
                       "largest_jump_scaled": float(jump.max()), "path_step_max_scaled": float(step.max()),
                       "over_5x": int(np.sum(ratio > 5.0))}
        if prefer == "nearest":
            out[prefer] |= forced_moves(inst, targets, path, np.array(answers), ratio, step, seed)
    return out


def least_largest_move(inst: Instrument, target: np.ndarray, before: np.ndarray, starts: list[np.ndarray]
                       ) -> float | None:
    """The least largest range-scaled joint move from ``before`` to a configuration inside the limits that meets
    ``target`` (the jump's own measure), SLSQP on ``(q, t)``: ``t`` least with ``|qⱼ − beforeⱼ| / rangeⱼ ≤ t``, from
    each of ``starts``; ``None``: none met it."""
    scale = inst.upper - inst.lower
    residual = goal_residual(inst, target)
    dof = inst.dof
    constraints = [{"type": "eq", "fun": lambda x: residual(x[:dof])},
                   {"type": "ineq", "fun": lambda x: np.r_[x[dof] - (x[:dof] - before) / scale,
                                                           x[dof] + (x[:dof] - before) / scale]}]
    bounds = [*zip(inst.lower, inst.upper, strict=True), (0.0, 1.0)]
    best = None
    for x0 in starts:
        t0 = float(np.max(np.abs(x0 - before) / scale))
        res = minimize(lambda x: x[dof], np.r_[x0, t0], jac=lambda x: np.r_[np.zeros(dof), 1.0], method="SLSQP",
                       bounds=bounds, constraints=constraints, options={"maxiter": 300, "ftol": 1e-14})
        q = inst.clamp(res.x[:dof])
        if feasible(inst, q, target):
            move = float(np.max(np.abs(q - before) / scale))
            best = move if best is None else min(best, move)
    return best


def forced_moves(inst: Instrument, targets: np.ndarray, path: np.ndarray, answers: np.ndarray, ratio: np.ndarray,
                 step: np.ndarray, seed: int) -> dict[str, Any]:
    """Of a stream's samples over 5× the path's step, those every solution forces: the least largest joint move from
    the previous answer to any configuration that meets the target (:func:`least_largest_move`, from the previous
    answer, the answer, the path's own configuration and four starts near the previous answer) is itself over 5×
    the path's step there, so no IK that answers from the previous answer could have moved less. Also counted:
    the samples where ``nearest``'s own optimum (the least range-scaled motion,
    :func:`~service.tools.prefer_eval.optimum_at`) moves a joint more than 5× the path's step; beside them the
    largest of the answer's move against the least one, and against that optimum's."""
    scale = inst.upper - inst.lower
    rng = np.random.default_rng(seed)
    forced, nearest_over, over_least, over_nearest = 0, 0, 0.0, 0.0
    over = np.flatnonzero(ratio > 5.0)
    for i in over:  # answers[i] → answers[i + 1], the target of sample i + 1
        before, target, answer = answers[i], targets[i + 1], answers[i + 1]
        starts = [before, answer, path[i + 1],
                  *(inst.clamp(before + rng.normal(0.0, 0.02, before.shape) * scale) for _ in range(4))]
        least = least_largest_move(inst, target, before, starts)
        moved = float(np.max(np.abs(answer - before) / scale))
        if least is not None:
            forced += least > 5.0 * step[i]
            over_least = max(over_least, moved / max(least, 1e-12))
        nearest = optimum_at(inst, target, before, 1.0 / scale, starts)
        if nearest is not None:
            its_move = float(np.max(np.abs(nearest[1] - before) / scale))
            nearest_over += its_move > 5.0 * step[i]
            over_nearest = max(over_nearest, moved / max(its_move, 1e-12))
    return {"over_5x_forced": int(forced), "over_5x_for_nearest_optimum": int(nearest_over),
            "answer_over_least_max": over_least if over.size else None,
            "answer_over_nearest_optimum_max": over_nearest if over.size else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=SHARED)
    parser.add_argument("--targets", type=int, default=300)
    parser.add_argument("--reference", type=int, default=40)
    parser.add_argument("--stream-s", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=2000)
    parser.add_argument("--stream-also", type=int, nargs="*", default=[2001, 2002, 2003],
                        help="more seeds of held-out chains, the stream alone on each (a check of the stream's "
                             "figures on chains the margin was not chosen on)")
    parser.add_argument("--out", type=Path, default=Path("experiments/results/prefer"))
    args = parser.parse_args()
    pool_keys = training_pool_keys(args.model)
    results: list[dict[str, Any]] = []
    tables = []
    for kind, inst in chains(args.seed, pool_keys):
        policy = PolicySolver.load(args.model, inst)
        solvers = [policy, GaussNewtonSolver(inst)]
        row: dict[str, Any] = {"kind": kind, "chain": chain_code(inst), "prefer": {}}
        for prefer in PREFERS:
            summary = evaluate_prefer(solvers, prefer, args.targets, args.seed, args.reference)
            row["prefer"][prefer] = summary
            tables.append(f"### {kind}: `{chain_code(inst)}`\n\n{prefer_table(summary)}")
            print(tables[-1], flush=True)
        row["stream"] = stream(policy, args.stream_s, args.seed)
        print(kind, json.dumps(row["stream"]), flush=True)
        results.append(row)
    also = []
    for seed in args.stream_also:
        for kind, inst in chains(seed, pool_keys):
            also.append({"seed": seed, "kind": kind, "chain": chain_code(inst),
                         "stream": stream(PolicySolver.load(args.model, inst), args.stream_s, seed)})
            print(seed, kind, json.dumps(also[-1]["stream"]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    model = model_info(args.model).model_id
    (args.out / "prefer_eval.json").write_text(json.dumps({"model": model, "seed": args.seed, "rows": results,
                                                           "streams_also": also}, indent=1) + "\n")
    lines = [f"`python experiments/prefer_eval.py` (model {model}, seed {args.seed}): held-out chains of 7 and 8 "
             f"joints, {args.targets} reachable poses each from starts near them (5 % of each joint's range), "
             f"within 0.01 mm and 0.01°; the optimum by SLSQP on the first {args.reference} (module docstring).", "",
             "Summary (the shared model as served; ratio to the optimum, median / p90; time per solve p50 µs, the "
             "same solves without a preference beside):", "",
             "| chain | joints at rest | prefer | reached | outside limits | ratio to optimum | without preference "
             "| p50 µs | without preference, p50 µs |", "|---|---|---|---|---|---|---|---|---|"]
    for row in results:
        for prefer in PREFERS:
            e = row["prefer"][prefer]["solvers"][policy.name]
            mine, chance = e[prefer], e["any"]
            lines.append(f"| {row['kind']} | `{row['chain']}` | {prefer} | {100 * mine['reached']:.2f} % | "
                         f"{mine['outside_limits']} | **{mine['ratio_median']:.3f}** / {mine['ratio_p90']:.3f} | "
                         f"{chance['ratio_median']:.3f} / {chance['ratio_p90']:.3f} | {mine['time_us_p50']:.0f} | "
                         f"{chance['time_us_p50']:.0f} |")
    lines += ["", f"Teleoperation: a smooth path at 1 kHz for {args.stream_s:g} s, each target solved from the last "
              "answer; the largest range-scaled joint jump between two answers against the path's own largest "
              f"step there (the chains above, then those of seed(s) {', '.join(map(str, args.stream_also))}, the "
              "stream alone):", "",
              "| chain | prefer | reached | jump / path step, max | p99 | samples over 5× | of them over 5× for "
              "nearest's own optimum | forced (for every solution) | their move / the least, max | their move / "
              "nearest's optimum's, max |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in [{**r, "seed": args.seed} for r in results] + also:
        for prefer in ("nearest", "any"):
            s = row["stream"][prefer]
            forced = " | ".join(f"{s[k]}" if k in s else "–" for k in ("over_5x_for_nearest_optimum", "over_5x_forced"))
            ratios = " | ".join("–" if s.get(k) is None else f"{s[k]:.3f}"
                                for k in ("answer_over_least_max", "answer_over_nearest_optimum_max"))
            lines.append(f"| seed {row['seed']}: {row['kind']} `{row['chain']}` | {prefer} | "
                         f"{100 * s['reached']:.2f} % | {s['jump_over_step_max']:.2f} | "
                         f"{s['jump_over_step_p99']:.2f} | {s['over_5x']} of {row['stream']['samples'] - 1} | "
                         f"{forced} | {ratios} |")
    lines += ["", "A sample over 5× is forced where the least largest joint move from the previous answer to any "
              "configuration that meets its target (SLSQP from seven starts, among them the path's own "
              "configuration) is itself over 5× the path's step: from that answer no IK could have moved less "
              "(`forced_moves`). Their move against the least, and against the largest joint move of `nearest`'s "
              "own optimum (the least range-scaled motion), says how far the answers were from either."]
    lines += ["", "Each chain and preference in full (policy and Gauss-Newton, each with and without it):", "",
              *tables]
    (args.out / "prefer_eval.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'prefer_eval.md'}")


if __name__ == "__main__":
    main()
