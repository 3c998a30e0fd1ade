"""The goals below a full pose, measured (``endo-ik eval --goal position|position_priority``).

``position``: ``n`` random reachable tip positions (from random joint vectors inside the limits), random
starts. Per solver: the share within 0.01 mm, the joint motion from the start (joints scaled by their
range, Euclidean norm) against the **minimal-displacement optimum**: the least such motion that puts the
tip on the target position inside the limits, found by scipy's SLSQP from three starts (the request's,
the target's joint vector, the solver's answer) and kept as the lowest that meets the position.

``position_priority``: ``n`` master poses off the instrument's set: a reachable pose turned by 1–10°
about a random axis, the start close to the answer (the target's joint vector moved by 0.2 mm / 0.01 rad:
teleoperation). Per solver: the share with the position within 0.01 mm, the orientation error against
the **bounded optimum at that position** (the least orientation error with the tip on the target position
inside the limits, SLSQP from the target's joint vector and the solver's answer). Against it: the ratio of the
medians, and the ratio per target (median, p90), an error within the tolerance (0.01°) counted as the tolerance: on
a chain that reaches the turned pose, meeting it is the optimum.

A solver that does not serve the goal (a policy whose model lacks it) is listed as such, not solved.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize

from service.core.goals import Goal, joint_motion
from service.core.kernels import kinematics as kin
from service.core.kernels.layout import chain_array
from service.core.kinematics import Array, Instrument, orientation_error_deg
from service.core.rotations import matrix_from_rotvec
from service.solvers.result import Tolerance

TOLERANCE = Tolerance(0.01, 0.01)


@dataclass(frozen=True)
class GoalTargets:
    """:param targets2base: ``(n, 4, 4)`` (a position goal's rotation is the identity). :param q_targets: the
    joint vectors the positions come from ``(n, J)``. :param q_starts: ``(n, J)``. :param off_deg: how far each
    master pose is turned off the instrument's set (position priority), degrees."""

    goal: Goal
    targets2base: Array
    q_targets: Array
    q_starts: Array
    off_deg: Array


def make_goal_targets(instrument: Instrument, goal: Goal, n: int, seed: int) -> GoalTargets:
    rng = np.random.default_rng(seed)
    q_targets = instrument.random_q(rng, n)
    targets = instrument.fk(q_targets).copy()
    off = np.zeros(n)
    if goal == "position":
        targets[:, :3, :3] = np.eye(3)
        q_starts = instrument.random_q(rng, n)
    else:
        off = rng.uniform(1.0, 10.0, n)
        axes = rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        for i in range(n):
            targets[i, :3, :3] = matrix_from_rotvec(axes[i] * np.radians(off[i])) @ targets[i, :3, :3]
        sigma = np.array([0.2 if t == "prismatic" else 0.01 for t in instrument.joint_types])
        q_starts = instrument.clamp(q_targets + rng.normal(0.0, sigma, size=q_targets.shape))
    return GoalTargets(goal, targets, q_targets, q_starts, off)


def _scaled_motion(instrument: Instrument, q: Array, q0: Array) -> float:
    return float(joint_motion(q, q0, instrument.lower, instrument.upper))


def _on_position(instrument: Instrument, target: Array) -> dict[str, Any]:
    """SLSQP's equality constraint: the tip on ``target``'s position, with its analytic Jacobian (the geometric
    Jacobian's linear rows), both by the compiled kinematics (:mod:`service.core.kernels.kinematics`: the same
    numbers as :class:`Instrument`'s, a tenth of numpy's cost per configuration; SLSQP calls them ~10⁵ times)."""
    chain = chain_array(instrument)
    position = np.ascontiguousarray(target[:3, 3], dtype=np.float64)
    tip, frames = np.empty((4, 4)), np.empty((instrument.dof, 4, 4))

    def jac(q: Array) -> Array:
        q = np.ascontiguousarray(q, dtype=np.float64)
        kin.fk_frames(q.copy(), chain, tip, frames)
        return kin.jacobian(q, tip, frames, chain)[:3]

    return {"type": "eq", "fun": lambda q: kin.tip_pose(np.ascontiguousarray(q, dtype=np.float64), chain)[:3, 3]
            - position, "jac": jac}


def minimal_motion(instrument: Instrument, target: Array, q0: Array, starts: list[Array]) -> float | None:
    """The least scaled joint motion from ``q0`` that puts the tip on ``target``'s position (``None``: none
    found within 1e-4 mm)."""
    scale = instrument.upper - instrument.lower
    best = None
    constraint = _on_position(instrument, target)
    for x0 in starts:
        res = minimize(lambda q: float(np.sum(((q - q0) / scale) ** 2)), x0, jac=lambda q: 2 * (q - q0) / scale ** 2,
                       constraints=[constraint], bounds=list(zip(instrument.lower, instrument.upper, strict=True)),
                       method="SLSQP", options={"maxiter": 300, "ftol": 1e-14})
        q = instrument.clamp(res.x)
        if np.linalg.norm(instrument.fk(q)[:3, 3] - target[:3, 3]) <= 1e-4:
            value = _scaled_motion(instrument, q, q0)
            best = value if best is None else min(best, value)
    return best


def best_orientation_at_position(instrument: Instrument, target: Array, starts: list[Array]) -> float | None:
    """The least orientation error (degrees) with the tip on ``target``'s position, inside the limits."""
    best = None
    constraint = _on_position(instrument, target)

    chain, goal = chain_array(instrument), np.ascontiguousarray(target, dtype=np.float64)

    def cost(q: Array) -> float:  # the compiled orientation error (the numbers of orientation_error_deg)
        return kin.pose_errors(np.ascontiguousarray(q, dtype=np.float64), goal, chain)[1] ** 2

    for x0 in starts:
        res = minimize(cost, x0, constraints=[constraint], bounds=list(zip(instrument.lower, instrument.upper,
                                                                             strict=True)),
                       method="SLSQP", options={"maxiter": 300, "ftol": 1e-14})
        q = instrument.clamp(res.x)
        if np.linalg.norm(instrument.fk(q)[:3, 3] - target[:3, 3]) <= 1e-4:
            value = float(orientation_error_deg(instrument.fk(q), target))
            best = value if best is None else min(best, value)
    return best


def evaluate_goal(solvers: list[Any], goal: Goal, n: int, seed: int, reference_n: int = 300) -> dict[str, Any]:
    """Every solver that serves ``goal`` on the same targets; the optimum on the first ``reference_n``."""
    inst = solvers[0].instrument
    targets = make_goal_targets(inst, goal, n, seed)
    out: dict[str, Any] = {"goal": goal, "targets": n, "seed": seed, "reference_targets": min(reference_n, n),
                           "solvers": {}}
    answers: dict[str, tuple[Array, Array]] = {}
    for solver in solvers:
        if goal not in getattr(solver, "goals", ("pose",)):
            out["solvers"][solver.name] = {"served": False, "goals": list(getattr(solver, "goals", ("pose",)))}
            continue
        solver.solve(targets.targets2base[0], targets.q_starts[0], TOLERANCE, goal=goal)  # warm: compiled kernels
        qs, t_us, pos, ori, alone = [], [], [], [], []
        for i in range(n):
            t0 = time.perf_counter_ns()
            r = solver.solve(targets.targets2base[i], targets.q_starts[i], TOLERANCE, goal=goal)
            t_us.append((time.perf_counter_ns() - t0) / 1e3)
            qs.append(r.q)
            pos.append(r.position_error_mm)
            ori.append(r.orientation_error_deg)
            alone.append((r.info.get("policy_position_error_mm", np.nan), r.info.get("policy_joint_motion", np.nan),
                          r.info.get("policy_orientation_error_deg", np.nan)))
            assert inst.within_limits(r.path).all()
        pos_a = np.array(pos)
        answers[solver.name] = (np.array(qs), pos_a)
        entry: dict[str, Any] = {"served": True, "position_within_0.01mm": float(np.mean(pos_a <= 0.01)),
                                 "time_us_p50": float(np.percentile(t_us, 50)),
                                 "time_us_p99": float(np.percentile(t_us, 99))}
        if goal == "position":
            motion = [_scaled_motion(inst, q, q0) for q, q0 in zip(qs, targets.q_starts, strict=True)]
            entry["joint_motion_median"] = float(np.median(motion))
        else:
            entry["orientation_error_deg_median"] = float(np.median(ori))
            entry["orientation_error_deg_p95"] = float(np.percentile(ori, 95))
        a = np.array(alone)
        if np.isfinite(a[:, 0]).all():  # a policy with a finish: what the policy's own answer was
            entry["policy_alone"] = {"position_within_0.01mm": float(np.mean(a[:, 0] <= 0.01)),
                                     "joint_motion_median": float(np.median(a[:, 1])),
                                     "orientation_error_deg_median": float(np.median(a[:, 2]))}
        out["solvers"][solver.name] = entry
    m = out["reference_targets"]
    for name, (qs_a, pos_a) in answers.items():
        entry = out["solvers"][name]
        ratios = []
        for i in range(m):
            if pos_a[i] > TOLERANCE.position_mm:  # compared where it met the position: a miss moves less
                continue
            if goal == "position":
                opt = minimal_motion(inst, targets.targets2base[i], targets.q_starts[i],
                                     [targets.q_starts[i], targets.q_targets[i], qs_a[i]])
                mine = _scaled_motion(inst, qs_a[i], targets.q_starts[i])
            else:
                opt = best_orientation_at_position(inst, targets.targets2base[i], [targets.q_targets[i], qs_a[i]])
                mine = float(orientation_error_deg(inst.fk(qs_a[i]), targets.targets2base[i]))
            if opt is not None:
                ratios.append((mine, opt))
        if ratios:
            mine_a, opt_a = np.array(ratios).T
            floor = 1e-9 if goal == "position" else TOLERANCE.orientation_deg  # a met orientation is the optimum
            per = np.maximum(mine_a, floor) / np.maximum(opt_a, floor)
            entry["reference"] = {"targets": len(ratios), "solver_median": float(np.median(mine_a)),  # its hits
                                  "optimum_median": float(np.median(opt_a)),
                                  "median_ratio": float(np.median(mine_a) / max(np.median(opt_a), 1e-300)),
                                  "ratio_per_target_median": float(np.median(per)),
                                  "ratio_per_target_p90": float(np.percentile(per, 90))}
    return out


def goal_table(summary: dict[str, Any]) -> str:
    goal = summary["goal"]
    lines = [f"Goal `{goal}`: {summary['targets']} targets, seed {summary['seed']}; the optimum on the first "
             f"{summary['reference_targets']} (scipy SLSQP, module docstring), compared where the solver met the "
             "position.", ""]
    m = summary["reference_targets"]
    if goal == "position":
        lines += [f"| solver | within 0.01 mm | joint motion median (scaled) | first {m}: solver / optimum median | "
                  "ratio of medians | per target median / p90 | time µs p50 / p99 |", "|---|---|---|---|---|---|---|"]
    else:
        lines += [f"| solver | position within 0.01 mm | orientation error ° median / p95 | first {m}: solver / "
                  "optimum median at that position | ratio of medians | per target median / p90 | "
                  "time µs p50 / p99 |", "|---|---|---|---|---|---|---|"]
    notes = []
    for name, e in summary["solvers"].items():
        if e.get("policy_alone"):
            a = e["policy_alone"]
            figure = (f"joint motion median {a['joint_motion_median']:.4g}" if goal == "position" else
                      f"orientation error median {a['orientation_error_deg_median']:.4g}°")
            notes.append(f"{name}: the policy's own answer, before its finish: "
                         f"{100 * a['position_within_0.01mm']:.2f} % within 0.01 mm, {figure}.")
        if not e["served"]:
            lines.append(f"| {name} | not served: it solves {', '.join(e['goals'])} goals only | | | | | |")
            continue
        ref = e.get("reference", {})
        ratio = f"{ref['median_ratio']:.3f} | {ref['ratio_per_target_median']:.3f} / " \
            f"{ref['ratio_per_target_p90']:.3f}" if ref else "– | –"
        opt = f"{ref['solver_median']:.4g} / {ref['optimum_median']:.4g}" if ref else "–"
        times = f"{e['time_us_p50']:.0f} / {e['time_us_p99']:.0f}"
        if goal == "position":
            lines.append(f"| {name} | {100 * e['position_within_0.01mm']:.2f} % | {e['joint_motion_median']:.4g} | "
                         f"{opt} | {ratio} | {times} |")
        else:
            lines.append(f"| {name} | {100 * e['position_within_0.01mm']:.2f} % | "
                         f"{e['orientation_error_deg_median']:.4g} / {e['orientation_error_deg_p95']:.4g} | {opt} | "
                         f"{ratio} | {times} |")
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"
