"""The paper's evaluation protocol (section III.B, Fig. 3), for any solver of :class:`service.solvers.result.Solver`.

Targets: ``n`` random joint vectors inside the limits, drawn from ``seed``; the first half is used as
drawn (every target reachable), the second half is scaled up by 20 % before the forward kinematics
(joint values past the limits: the paper's mostly unreachable half). Start configurations: random
inside the limits, from the same seed. Each solver solves every target once, one request at a time
as the service runs them, timed with ``time.perf_counter_ns`` around ``solve`` alone.

Numbers per solver and half: position error (mm) and orientation error (deg) as median, p95 and max;
success rate at 0.1 mm and 0.1° (the paper's final level) and at 0.01 mm and 0.01°; paths with a
joint outside the limits (must be zero); iterations; solve time p50 and p99 (µs).
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.core.kinematics import Array, Instrument
from service.solvers.result import Solver

HALVES = ("reachable", "scaled")
HALF_TITLES = {"reachable": "reachable half (q inside limits)", "scaled": "scaled half (q × 1.2, mostly unreachable)"}
SUCCESS_LEVELS = ((0.1, 0.1), (0.01, 0.01))


@dataclass(frozen=True)
class TargetSet:
    """The protocol's targets.

    :param targets2base: target tip poses ``(n, 4, 4)``.
    :param q_targets: the joint vectors they were made from ``(n, J)`` (the second half scaled).
    :param q_starts: start configurations ``(n, J)``, inside the limits.
    :param half: ``"reachable"`` or ``"scaled"`` per target ``(n,)``.
    """

    targets2base: Array
    q_targets: Array
    q_starts: Array
    half: np.ndarray


def make_targets(instrument: Instrument, n: int, seed: int, scale: float = 1.2) -> TargetSet:
    """The protocol's ``n`` targets and start configurations from ``seed`` (see the module docstring)."""
    if n < 2:
        raise ValueError(f"targets: expected at least 2 (one per half), got {n}")
    rng = np.random.default_rng(seed)
    q_targets = instrument.random_q(rng, n)
    n_reach = n // 2
    q_targets[n_reach:] *= scale
    q_starts = instrument.random_q(rng, n)
    half = np.array([HALVES[0]] * n_reach + [HALVES[1]] * (n - n_reach))
    return TargetSet(instrument.fk(q_targets), q_targets, q_starts, half)


@dataclass(frozen=True)
class SolverRun:
    """Per-target outcomes of one solver, arrays of length ``n``."""

    solver: str
    position_error_mm: Array
    orientation_error_deg: Array
    steps: np.ndarray
    time_us: Array
    status: np.ndarray
    limit_violations: np.ndarray  # configurations outside the limits, per path


def run_solver(solver: Solver, targets: TargetSet, progress: tqdm | None = None) -> SolverRun:
    """Solve every target one at a time and record errors, steps, time and limit violations."""
    n = len(targets.half)
    pos, ori, t_us = np.empty(n), np.empty(n), np.empty(n)
    steps, violations = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    status = np.empty(n, dtype=object)
    inst = solver.instrument
    solver.solve(targets.targets2base[0], targets.q_starts[0])  # untimed: loads compiled kernels, warms caches
    for i in range(n):
        t0 = time.perf_counter_ns()
        result = solver.solve(targets.targets2base[i], targets.q_starts[i])
        t_us[i] = (time.perf_counter_ns() - t0) / 1e3
        pos[i], ori[i] = result.position_error_mm, result.orientation_error_deg
        steps[i], status[i] = result.steps, result.status
        violations[i] = int(np.count_nonzero(~np.asarray(inst.within_limits(result.path))))
        if progress is not None:
            progress.update(1)
    return SolverRun(solver.name, pos, ori, steps, t_us, status, violations)


def _stats(values: Array) -> dict[str, float]:
    return {
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "max": float(np.max(values)),
    }


def summarize(run: SolverRun, targets: TargetSet) -> dict[str, Any]:
    """The protocol's numbers for one solver, per half."""
    out: dict[str, Any] = {}
    for half in HALVES:
        m = targets.half == half
        pos, ori = run.position_error_mm[m], run.orientation_error_deg[m]
        success = {
            f"{p_mm:g}mm_{o_deg:g}deg": float(np.mean((pos <= p_mm) & (ori <= o_deg)))
            for p_mm, o_deg in SUCCESS_LEVELS
        }
        out[half] = {
            "targets": int(m.sum()),
            "position_error_mm": _stats(pos),
            "orientation_error_deg": _stats(ori),
            "success_rate": success,
            "status": {s: int(np.sum(run.status[m] == s)) for s in ("reached", "unreachable", "failed")},
            "limit_violations": int(run.limit_violations[m].sum()),
            "steps": {"median": float(np.median(run.steps[m])), "p95": float(np.percentile(run.steps[m], 95)),
                      "max": int(run.steps[m].max())},
            "time_us": {
                "p50": float(np.percentile(run.time_us[m], 50)),
                "p99": float(np.percentile(run.time_us[m], 99)),
                "max": float(np.max(run.time_us[m])),
            },
        }
    return out


def markdown_table(summary: dict[str, Any]) -> str:
    """One row per solver and half; errors in mm and degrees as labelled."""
    head = (
        "| solver | half | pos. error mm median / p95 / max | orient. error ° median / p95 / max "
        "| success 0.1 mm & 0.1° | success 0.01 mm & 0.01° | limit violations | steps median / p95 "
        "| time µs p50 / p99 |\n|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for name, per_half in summary["solvers"].items():
        for half in HALVES:
            s = per_half[half]
            p, o, st, t = s["position_error_mm"], s["orientation_error_deg"], s["steps"], s["time_us"]
            rate = s["success_rate"]
            rows.append(
                f"| {name} | {half} | {p['median']:.3g} / {p['p95']:.3g} / {p['max']:.3g} "
                f"| {o['median']:.3g} / {o['p95']:.3g} / {o['max']:.3g} "
                f"| {100 * rate['0.1mm_0.1deg']:.2f} % | {100 * rate['0.01mm_0.01deg']:.2f} % "
                f"| {s['limit_violations']} | {st['median']:.0f} / {st['p95']:.0f} | {t['p50']:.0f} / {t['p99']:.0f} |"
            )
    return head + "\n".join(rows) + "\n" + best_effort_comparison(summary)


def best_effort_comparison(summary: dict[str, Any], baseline: str = "dls") -> str:
    """Each other solver's scaled half against ``baseline``'s: the four figures, and which are at or below."""
    solvers = summary["solvers"]
    if baseline not in solvers or len(solvers) < 2:
        return ""
    base = solvers[baseline]["scaled"]
    figures = (("position_error_mm", "median", "pos. median", "mm"), ("position_error_mm", "p95", "pos. p95", "mm"),
               ("orientation_error_deg", "median", "orient. median", "°"),
               ("orientation_error_deg", "p95", "orient. p95", "°"))
    lines = [f"\nScaled half, best effort against {baseline} (at or below it: ✓):\n"]
    for name, per_half in solvers.items():
        if name == baseline:
            continue
        mine = per_half["scaled"]
        parts = [f"{label} {mine[key][stat]:.4g} vs {base[key][stat]:.4g} {unit} "
                 f"{'✓' if mine[key][stat] <= base[key][stat] else '✗'}" for key, stat, label, unit in figures]
        met = sum(mine[key][stat] <= base[key][stat] for key, stat, _, _ in figures)
        lines.append(f"- {name}: {'; '.join(parts)} ({met} of 4)")
    return "\n".join(lines) + "\n"


def box_plot(runs: Sequence[SolverRun], targets: TargetSet, path: Path) -> None:
    """Fig. 3 of the paper: position error, orientation error and time, one box per solver and half."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    metrics = (("position_error_mm", "position error (mm)"), ("orientation_error_deg", "orientation error (deg)"),
               ("time_us", "solve time (µs)"))
    for ax, (attr, label) in zip(axes, metrics, strict=True):
        data, names = [], []
        for run in runs:
            for half in HALVES:
                values = getattr(run, attr)[targets.half == half]
                data.append(np.maximum(values, 1e-9))
                names.append(f"{run.solver}\n{half}")
        ax.boxplot(data, tick_labels=names, whis=(5, 95), flierprops={"marker": "+", "markeredgecolor": "red",
                   "markersize": 3}, medianprops={"color": "red"})
        ax.set_yscale("log")
        ax.set_title(label)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle(f"IK evaluation, {len(targets.half)} targets (whiskers 5-95 %, + outliers)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate(
    solvers: Sequence[Solver], n: int, seed: int, out_dir: Path | None, progress: bool = True
) -> dict[str, Any]:
    """Run the protocol for each solver; write ``eval.md``, ``eval.json`` and ``eval_boxplot.png`` to ``out_dir``."""
    if not solvers:
        raise ValueError("solvers: expected at least one")
    instrument = solvers[0].instrument
    targets = make_targets(instrument, n, seed)
    bar = tqdm(total=n * len(solvers), desc="eval", unit="solve", disable=not progress)
    runs = []
    for solver in solvers:
        bar.set_postfix_str(solver.name)
        runs.append(run_solver(solver, targets, bar))
    bar.close()
    summary: dict[str, Any] = {
        "protocol": {
            "targets": n, "seed": seed, "scale_unreachable": 1.2,
            "instrument_sha256": instrument.description.sha256,
        },
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "solvers": {run.solver: summarize(run, targets) for run in runs},
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "eval.json").write_text(json.dumps(summary, indent=2) + "\n")
        header = f"Evaluation: {n} targets, seed {seed}, " + ", ".join(HALF_TITLES.values()) + ".\n\n"
        (out_dir / "eval.md").write_text(header + markdown_table(summary))
        box_plot(runs, targets, out_dir / "eval_boxplot.png")
    return summary
