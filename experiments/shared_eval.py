"""The shared model against the issue's bar: held-out structures zero-shot, and Table I's family beside the
structure-specific model, every solver in one process.

    python experiments/shared_eval.py [--model service/data/policy_shared.onnx] [--structures 6] [--targets 500]
                                  [--seed 1000] [--out docs/results/shared_model]

- **Held-out structures**: ``--structures`` random chains per joint count (3–8; the bar is on 4, 5 and 6), drawn
  from ``--seed`` (the training pool is drawn from its config's ``pool_seed``; a drawn chain equal to a pool chain
  would be refused, none is), straight at rest, never trained on. For each, ``--targets`` reachable targets (tip
  poses of random joint vectors inside the limits) from random starts, within 0.01 mm and 0.01°: the shared model
  (as served: the fused loop, its best efforts finished), the Newton loop it corrects (the same loop with no
  correction: what the model is before training), and the compiled Gauss-Newton from the same start. Every
  commanded point checked inside the limits and finite.
- **Table I's family**: 50 members drawn from the structure-specific model's family, 300 targets each (as
  ``experiments/family_sweep.py``), the shared model and ``service/data/policy.onnx``.
- **Solve time** on Table I: 1,000 reachable targets from random starts, p50 / p99 of the shared model, the
  structure-specific model and Gauss-Newton, in turn over the same targets, five passes: the pass of median ratio
  reported, with each pass's ratio (``--time-also`` times more models beside them; ``--timing-only`` skips the rest).

Writes ``shared_eval.md`` and ``shared_eval.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.core.family import InstrumentFamily, parameters
from service.core.formulation import Formulation
from service.core.kinematics import Instrument
from service.core.structure import rest_axes
from service.solvers.gauss_newton import GaussNewtonConfig, GaussNewtonSolver
from service.solvers.onnx_policy import OnnxPolicy, model_info, shipped_model_path
from service.solvers.policy import PolicySolver
from service.solvers.result import SolveResult, Tolerance
from training.config import written_config
from training.shared import structure_pool
from training.structures import JOINT_COUNTS, random_structure

TOL = Tolerance(0.01, 0.01)
SHARED = shipped_model_path().parent / "policy_shared.onnx"


def chain_code(inst: Instrument) -> str:
    """``I Rb Vb Vr``: each joint's type and what it does at rest (see experiments/results/structures)."""
    code = {"insertion": "I", "bend": "b", "roll": "r"}
    return " ".join(("R" if kind == "rolling" else "" if kind == "prismatic" else "V") + code[axis]
                    for kind, axis in zip(inst.joint_types, rest_axes(inst) or [], strict=True))


def sound(inst: Instrument, result: SolveResult) -> bool:
    """Every commanded point finite and inside the limits."""
    path = np.asarray(result.path)
    return bool(np.all(np.isfinite(path)) and np.all(inst.within_limits(path)))


def rate(results: list[SolveResult]) -> float:
    return 100.0 * float(np.mean([r.status == "reached" for r in results]))


def held_out(model: Path, counts: tuple[int, ...], per_count: int, n: int, seed: int,
             pool_keys: set[tuple], restarts: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for count in counts:
        for k in range(per_count):
            desc = random_structure(rng, count, name=f"held-out-{count}-{k}")
            if _key(desc) in pool_keys:
                raise RuntimeError(f"{desc.name} is a training structure")
            inst = Instrument(desc)
            shared = PolicySolver.load(model, inst, restarts=0)
            restarted = PolicySolver.load(model, inst, restarts=restarts)

            def zero(obs: np.ndarray, dof: int = inst.dof) -> np.ndarray:
                return np.zeros((obs.shape[0], dof))

            floor = PolicySolver(zero, shared.formulation, inst, "newton-loop", polish=None)
            gn = GaussNewtonSolver(inst)
            gn_restarted = GaussNewtonSolver(inst, GaussNewtonConfig(pose_restarts=restarts))
            targets, starts = inst.fk(inst.random_q(rng, n)), inst.random_q(rng, n)
            ours = [shared.solve(targets[i], starts[i], TOL) for i in range(n)]
            again = [restarted.solve(targets[i], starts[i], TOL) for i in range(n)]
            theirs_again = [gn_restarted.solve(targets[i], starts[i], TOL) for i in range(n)]
            base = [floor.solve(targets[i], starts[i], TOL) for i in range(n)]
            theirs = [gn.solve(targets[i], starts[i], TOL) for i in range(n)]
            steps = [r.steps for r in ours if r.status == "reached"] or [0]
            row = {"joints": count, "chain": chain_code(inst), "name": desc.name, "shared": rate(ours),
                   "steps_median": float(np.median(steps)), "newton_loop": rate(base), "gauss_newton": rate(theirs),
                   "restarted": rate(again), "gauss_newton_restarted": rate(theirs_again),
                   "unsound": int(sum(not sound(inst, r) for r in ours + again)),
                   "bends": sum(a == "bend" for a in rest_axes(inst) or []),
                   "rolling": sum(t == "rolling" for t in inst.joint_types)}
            rows.append(row)
            print(f"{count} joints {row['chain']:28s} shared {row['shared']:5.1f} %  newton loop "
                  f"{row['newton_loop']:5.1f} %  GN {row['gauss_newton']:5.1f} %  steps {row['steps_median']:.0f}  "
                  f"restarted {row['restarted']:5.1f} %  GN restarted {row['gauss_newton_restarted']:5.1f} %",
                  flush=True)
    return rows


def _key(desc: object) -> tuple:
    """A chain's kinematics, its name left out."""
    return tuple(sorted(parameters(desc).items())) + tuple(j.type for j in desc.joints)  # type: ignore[attr-defined]


def training_pool_keys(model: Path) -> set[tuple]:
    """The :func:`_key` of every chain in ``model``'s training pool (from the configuration it was trained with):
    what a held-out chain is not."""
    config = written_config(json.loads(model_info(model).metadata["endo_ik.train_config"]))
    return {_key(d) for d in structure_pool(config)}


def family(model: Path, members: int, n: int, seed: int) -> dict:
    table = Instrument.default()
    fam = OnnxPolicy.load(None, table).info.family
    assert isinstance(fam, InstrumentFamily)
    rng = np.random.default_rng(seed)
    out = {"members": members, "targets": members * n, "shared": 0, "specific": 0, "unsound": 0}
    for _ in range(members):
        inst = Instrument(fam.sample(rng))
        shared, specific = PolicySolver.load(model, inst), PolicySolver.load(None, inst)
        targets, starts = inst.fk(inst.random_q(rng, n)), inst.random_q(rng, n)
        for i in range(n):
            a, b = shared.solve(targets[i], starts[i], TOL), specific.solve(targets[i], starts[i], TOL)
            out["shared"] += a.status == "reached"
            out["specific"] += b.status == "reached"
            out["unsound"] += not sound(inst, a)
    print(f"Table I's family: shared {out['shared']} / {out['targets']}, structure-specific {out['specific']}",
          flush=True)
    return out


def timing(model: Path, n: int, seed: int, passes: int = 5, others: tuple[Path, ...] = ()) -> dict:
    """p50 and p99 of each solver over ``n`` targets, ``passes`` times, the solvers in turn on each target (so that
    the machine's drift falls on all alike); the pass whose ratio of shared to specific is the median is reported, with
    every pass's ratio."""
    inst = Instrument.default()
    rng = np.random.default_rng(seed)
    targets, starts = inst.fk(inst.random_q(rng, n)), inst.random_q(rng, n)
    solvers: dict[str, Any] = {"shared": PolicySolver.load(model, inst), "specific": PolicySolver.load(None, inst),
                               "gauss_newton": GaussNewtonSolver(inst)}
    solvers.update({str(p): PolicySolver.load(p, inst) for p in others})
    for s in solvers.values():  # compiled and warm
        for i in range(50):
            s.solve(targets[i], starts[i], TOL)
    runs = []
    for _ in range(passes):
        times: dict[str, list[float]] = {k: [] for k in solvers}
        steps: dict[str, list[int]] = {k: [] for k in solvers}
        for i in range(n):
            for name, s in solvers.items():
                t0 = time.perf_counter()
                r = s.solve(targets[i], starts[i], TOL)
                times[name].append(time.perf_counter() - t0)
                steps[name].append(r.steps)
        one: dict[str, Any] = {name: {"p50_us": 1e6 * float(np.median(t)), "p99_us": 1e6 * float(np.percentile(t, 99)),
                                      "steps_median": float(np.median(steps[name]))} for name, t in times.items()}
        one["ratio_to_specific"] = one["shared"]["p50_us"] / one["specific"]["p50_us"]
        runs.append(one)
    ratios = [r["ratio_to_specific"] for r in runs]
    out = runs[int(np.argsort(ratios)[len(ratios) // 2])]
    out["ratios_per_pass"] = ratios
    print(json.dumps(out), flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=SHARED)
    parser.add_argument("--structures", type=int, default=6, help="held-out chains per joint count")
    parser.add_argument("--targets", type=int, default=500, help="targets per held-out chain")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--family-members", type=int, default=50)
    parser.add_argument("--restarts", type=int, default=None, help="a best effort's restarts (default: the model's)")
    parser.add_argument("--time-also", type=Path, nargs="*", default=[], help="more models timed beside it on Table I")
    parser.add_argument("--timing-only", action="store_true", help="the solve times alone")
    parser.add_argument("--out", type=Path, default=Path("experiments/results/shared_model"))
    args = parser.parse_args()
    if args.timing_only:
        print(json.dumps(timing(args.model, 1000, args.seed + 2, others=tuple(args.time_also)), indent=1))
        return
    pool_keys = training_pool_keys(args.model)
    restarts = args.restarts if args.restarts is not None else model_formulation(args.model).restarts
    rows = held_out(args.model, JOINT_COUNTS, args.structures, args.targets, args.seed, pool_keys, restarts)
    fam = family(args.model, args.family_members, 300, args.seed + 1)
    speed = timing(args.model, 1000, args.seed + 2, others=tuple(args.time_also))
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"model": model_info(args.model).model_id, "held_out": rows, "family": fam, "timing": speed,
              "seed": args.seed, "targets": args.targets, "restarts": restarts}
    (args.out / "shared_eval.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "shared_eval.md").write_text(report(result))
    print(f"wrote {args.out / 'shared_eval.md'}")


def model_formulation(path: Path) -> Formulation:
    return Formulation.from_json(model_info(path).metadata["endo_ik.formulation"])


def report(r: dict) -> str:
    n = r["targets"]
    lines = [f"`python experiments/shared_eval.py` (model {r['model']}, seed {r['seed']}): held-out random chains "
             f"(never "
             f"trained on), {n} reachable targets each from random starts, within 0.01 mm and 0.01°.", "",
             "Joints at rest: `I` insertion, `Rb` a rolling joint (a bend), `Vb` a revolute bend, `Vr` a revolute "
             "roll. *one start*: the loop from the request's start alone; *restarts*: a best effort tried again "
             f"from up to {r['restarts']} fixed starts (`formulation.restarts`, as served); *Newton loop*: the same "
             "loop with no correction (the model before training); *Gauss-Newton*: the compiled bounded Gauss-Newton "
             f"from the same start (100 iterations), alone and with the same {r['restarts']} restarts. *outside "
             "limits*: commanded points outside the limits or not finite, of both shared-model columns.", "",
             "| joints | chain | shared, one start | steps median | shared, restarts | Newton loop | Gauss-Newton | "
             "Gauss-Newton, restarts | outside limits |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in r["held_out"]:
        lines.append(f"| {row['joints']} | {row['chain']} | {row['shared']:.1f} % | {row['steps_median']:.0f} | "
                     f"**{row['restarted']:.1f} %** | {row['newton_loop']:.1f} % | {row['gauss_newton']:.1f} % | "
                     f"{row['gauss_newton_restarted']:.1f} % | {row['unsound']} |")
    lines += ["", "Mean (worst) over the chains of each joint count:", "",
              "| joints | chains | shared, one start | shared, restarts | Newton loop | Gauss-Newton | "
              "Gauss-Newton, restarts |", "|---|---|---|---|---|---|---|"]
    for count in sorted({row["joints"] for row in r["held_out"]}):
        rows = [row for row in r["held_out"] if row["joints"] == count]

        def cell(key: str, rows: list[dict] = rows) -> str:
            return f"{np.mean([x[key] for x in rows]):.2f} % ({min(x[key] for x in rows):.1f} %)"

        lines.append(f"| {count} | {len(rows)} | {cell('shared')} | **{cell('restarted')}** | {cell('newton_loop')} | "
                     f"{cell('gauss_newton')} | {cell('gauss_newton_restarted')} |")
    f, t = r["family"], r["timing"]
    lines += ["", f"Table I's family ({f['members']} members of `policy.onnx`'s family, {f['targets']} targets): "
              f"shared model {f['shared']} / {f['targets']} ({100 * f['shared'] / f['targets']:.2f} %), "
              f"structure-specific model {f['specific']} / {f['targets']} "
              f"({100 * f['specific'] / f['targets']:.2f} %); commanded points outside the limits: {f['unsound']}.", "",
              "Solve time on Table I (1,000 reachable targets from random starts, in turn, one process):", "",
              "| solver | p50 µs | p99 µs | steps median |", "|---|---|---|---|"]
    for name, label in (("shared", "shared model"), ("specific", "structure-specific model (`policy.onnx`)"),
                        ("gauss_newton", "Gauss-Newton")):
        lines.append(f"| {label} | {t[name]['p50_us']:.1f} | {t[name]['p99_us']:.1f} | {t[name]['steps_median']:.0f} |")
    lines += ["", f"Shared / structure-specific p50: **{t['ratio_to_specific']:.2f}×** (the median of "
              f"{len(t['ratios_per_pass'])} passes over the targets; every pass: "
              f"{', '.join(f'{x:.2f}' for x in t['ratios_per_pass'])}).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
