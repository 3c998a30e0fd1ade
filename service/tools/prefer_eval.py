"""Which solution, measured (``endo-ik eval --prefer nearest|smooth``): each solver's answers against the optimum
of the preference (:mod:`service.core.goals`).

``n`` reachable pose targets (the tips of random joint vectors inside the limits), each from a start close to its
answer as in teleoperation (the target's joint vector moved by 5 % of each joint's range, clamped). Per solver: the
share reached within 0.01 mm and 0.01°, configurations outside the limits (none allowed), and the solve time with
the preference against the same solves without one (``any``), both p50 / p99. Against the **optimum** (scipy's
SLSQP: the least cost with the pose met within 1e-4 mm and 1e-4° inside the limits, from the target's joint vector,
the start, each solver's answer and two seeded draws; the lowest kept), on the first ``reference_n`` reached: the
ratio per target, median and p90. ``nearest``'s ratio is of the range-scaled joint motion from the start (the
optimum's is the least), ``smooth``'s of the bending ``Σ qⱼ²`` over the bends (:func:`service.core.goals.
preference_cost`); without a preference the same ratios say what chance gave. An instrument whose pose goal leaves
no freedom (six joints or fewer) has nothing to choose: every ratio is the answer's own, and the table says so.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import minimize

from service.core.goals import freedom, preference_cost, preference_terms
from service.core.kernels import kinematics as kin
from service.core.kernels.layout import chain_array
from service.core.kinematics import Array, Instrument, orientation_error_deg
from service.core.structure import bending_joints
from service.core.types import Prefer
from service.solvers.result import Tolerance

TOLERANCE = Tolerance(0.01, 0.01)
START_SPREAD = 0.05  # a start's distance from its answer, a share of each joint's range (teleoperation)
FEASIBLE_MM, FEASIBLE_DEG = 1e-4, 1e-4  # an optimum's pose within these


def make_targets(instrument: Instrument, n: int, seed: int) -> tuple[Array, Array, Array]:
    """``(targets2base (n, 4, 4), q_targets (n, J), q_starts (n, J))``: reachable poses, starts near them."""
    rng = np.random.default_rng(seed)
    q_targets = instrument.random_q(rng, n)
    scale = instrument.upper - instrument.lower
    starts = instrument.clamp(q_targets + rng.normal(0.0, START_SPREAD, q_targets.shape) * scale)
    return instrument.fk(q_targets).copy(), q_targets, starts


def optimum(instrument: Instrument, target: Array, ref: Array, w: Array, starts: list[Array]) -> float | None:
    """The least ``Σ (wⱼ·(qⱼ − refⱼ))²`` over the configurations inside the limits whose tip meets ``target``
    (within :data:`FEASIBLE_MM` and :data:`FEASIBLE_DEG`), SLSQP from each of ``starts``; ``None``: none met it."""
    best = optimum_at(instrument, target, ref, w, starts)
    return None if best is None else best[0]


def goal_residual(instrument: Instrument, target: Array) -> Callable[[Array], Array]:
    """``q`` → its pose error against ``target`` for SLSQP's equality constraint, a hundredth of a radian weighed as
    a millimetre."""
    error = kin.pose_error_at(chain_array(instrument), target)

    def residual(q: Array) -> Array:
        e = error(q)
        e[3:] *= 100.0
        return e

    return residual


def feasible(instrument: Instrument, q: Array, target: Array) -> bool:
    """Whether ``q``'s tip meets ``target`` within :data:`FEASIBLE_MM` and :data:`FEASIBLE_DEG` (an optimum's)."""
    T = instrument.fk(q)
    return bool(np.linalg.norm(T[:3, 3] - target[:3, 3]) <= FEASIBLE_MM
                and orientation_error_deg(T, target) <= FEASIBLE_DEG)


def optimum_at(instrument: Instrument, target: Array, ref: Array, w: Array, starts: list[Array]
               ) -> tuple[float, Array] | None:
    """:func:`optimum` and the configuration that has it."""
    constraint = {"type": "eq", "fun": goal_residual(instrument, target)}
    bounds = list(zip(instrument.lower, instrument.upper, strict=True))
    best: tuple[float, Array] | None = None
    for x0 in starts:
        res = minimize(lambda q: preference_cost(q, ref, w), x0, jac=lambda q: 2.0 * w * w * (q - ref),
                       constraints=[constraint], bounds=bounds, method="SLSQP",
                       options={"maxiter": 300, "ftol": 1e-14})
        q = instrument.clamp(res.x)
        if feasible(instrument, q, target):
            value = preference_cost(q, ref, w)
            if best is None or value < best[0]:
                best = (value, q)
    return best


def _ratio(prefer: Prefer, mine: float, best: float) -> float:
    """``nearest``: motion against the least motion (the square roots of the costs); ``smooth``: bending against
    the least bending (the costs)."""
    if best <= 1e-18:
        return 1.0 if mine <= 1e-18 else math.inf
    return math.sqrt(mine / best) if prefer == "nearest" else mine / best


def evaluate_prefer(solvers: list[Any], prefer: Prefer, n: int, seed: int, reference_n: int = 100) -> dict[str, Any]:
    """Every solver on the same targets, with ``prefer`` and without (``any``); the optimum on the first
    ``reference_n`` targets."""
    inst = solvers[0].instrument
    targets, q_targets, starts = make_targets(inst, n, seed)
    bends = bending_joints(inst)
    out: dict[str, Any] = {"prefer": prefer, "targets": n, "seed": seed, "reference_targets": min(reference_n, n),
                           "instrument": inst.description.name, "joints": inst.dof,
                           "freedom": freedom("pose", inst.dof), "solvers": {}}
    answers: dict[str, dict[str, list[Any]]] = {}
    for solver in solvers:
        entry: dict[str, Any] = {}
        got: dict[str, list[Any]] = {}
        asks: tuple[Prefer, ...] = (prefer, "any")
        for asked in asks:
            solver.solve(targets[0], starts[0], TOLERANCE, prefer=asked)  # warm: compiled kernels
            qs, reached, t_us, outside = [], [], [], 0
            for i in range(n):
                t0 = time.perf_counter_ns()
                r = solver.solve(targets[i], starts[i], TOLERANCE, prefer=asked)
                t_us.append((time.perf_counter_ns() - t0) / 1e3)
                qs.append(np.array(r.q))
                reached.append(r.status == "reached")
                outside += int(not inst.within_limits(r.path).all() or not np.isfinite(r.path).all())
            got[asked] = [qs, reached]
            entry[asked] = {"reached": float(np.mean(reached)), "outside_limits": outside,
                            "time_us_p50": float(np.percentile(t_us, 50)),
                            "time_us_p99": float(np.percentile(t_us, 99))}
        answers[solver.name] = got
        out["solvers"][solver.name] = entry
    m = out["reference_targets"]
    best: list[float | None] = []
    for i in range(m):  # one optimum per target, seeded by every answer
        ref, w = preference_terms(prefer, starts[i], inst.lower, inst.upper, bends)
        seeds = [q_targets[i], starts[i], *(qs[i] for got in answers.values() for qs, _ in got.values()),
                 *inst.random_q(np.random.default_rng(seed * 1000 + i), 2)]
        best.append(optimum(inst, targets[i], ref, w, seeds))
    for name, got in answers.items():
        for kind, (qs, reached) in got.items():
            ratios = []
            for i in range(m):
                lowest = best[i]
                if reached[i] and lowest is not None:
                    ref, w = preference_terms(prefer, starts[i], inst.lower, inst.upper, bends)
                    ratios.append(_ratio(prefer, preference_cost(qs[i], ref, w), lowest))
            if ratios:
                out["solvers"][name][kind]["ratio_median"] = float(np.median(ratios))
                out["solvers"][name][kind]["ratio_p90"] = float(np.percentile(ratios, 90))
                out["solvers"][name][kind]["compared"] = len(ratios)
    return out


def prefer_table(summary: dict[str, Any]) -> str:
    prefer = summary["prefer"]
    what = "joint motion from the start (range-scaled) against the least" if prefer == "nearest" else \
        "bending (Σ q² over the bends) against the least"
    lines = [f"Preference `{prefer}` on {summary['instrument']} ({summary['joints']} joints; a pose leaves "
             f"{summary['freedom']} degree(s) of freedom): {summary['targets']} reachable poses from starts near "
             f"them, seed {summary['seed']}; {what}, the optimum by SLSQP on the first {summary['reference_targets']}.",
             ""]
    if summary["freedom"] == 0:
        lines += ["No freedom: every configuration that meets a pose is isolated; the preference changes nothing.", ""]
    lines += ["| solver | prefer | reached (0.01 mm, 0.01°) | outside limits | ratio to optimum median / p90 | "
              "time µs p50 / p99 |", "|---|---|---|---|---|---|"]
    for name, entry in summary["solvers"].items():
        for asked, e in entry.items():
            ratio = f"{e['ratio_median']:.3f} / {e['ratio_p90']:.3f} ({e['compared']})" if "compared" in e else "–"
            lines.append(f"| {name} | {asked} | {100 * e['reached']:.2f} % | {e['outside_limits']} | {ratio} | "
                         f"{e['time_us_p50']:.0f} / {e['time_us_p99']:.0f} |")
    return "\n".join(lines) + "\n"
