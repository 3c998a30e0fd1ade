"""How far a model carries: zero-shot precision as each parameter of its instrument is scaled, inside and past
the model's family (the model card's sweep).

    python experiments/family_sweep.py                          # the shipped model, Table I
    python experiments/family_sweep.py --instrument snake-6dof --out experiments/results/family_sweep_snake6

For every parameter (each nonzero length, the rolling radii together, every limit together, every length
together) and each scale, and for a θ assembly offset added to every joint: ``--targets`` random reachable
targets from random starts, solved by the policy alone (the service's fused loop), counted within 0.01 mm and
0.01°. Points past the family are solved with the family check off (``OnnxPolicy.load(check_family=False)``):
the service would refuse them. Writes ``family_sweep.md``, ``family_sweep.json`` and ``family_sweep.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from service.core.description import InstrumentDescription, load_description
from service.core.family import InstrumentFamily, parameters
from service.core.kinematics import Instrument
from service.solvers.fused import FusedLoop
from service.solvers.onnx_policy import OnnxPolicy, model_for
from service.solvers.policy import PolicySolver
from service.solvers.result import pose_errors

SCALES = (0.5, 0.6, 0.7, 0.75, 0.8, 0.9, 1.0, 1.1, 1.2, 1.25, 1.3, 1.4, 1.5)
OFFSETS_RAD = (-0.08, -0.06, -0.04, -0.02, -0.01, 0.0, 0.01, 0.02, 0.04, 0.06, 0.08)


def groups(nominal: dict[str, float]) -> dict[str, list[str]]:
    """The swept parameters: each nonzero length alone, then the radii, the limits and every length together."""
    lengths = [k for k, v in nominal.items() if v != 0.0 and k.rsplit(".", 1)[-1] in ("a", "d", "tool_length")]
    radii = [k for k, v in nominal.items() if k.endswith("rolling_radius")]
    limits = [k for k, v in nominal.items() if k.endswith((".lower", ".upper")) and v != 0.0]
    out = {k: [k] for k in lengths}
    if radii:
        out["every rolling radius"] = radii
    out["every limit"] = limits
    out["every length and radius"] = lengths + radii
    return out


def other_structures(nominal: InstrumentDescription) -> dict[str, InstrumentDescription]:
    """Chains of the same joint count and another structure: what no family of ``nominal`` holds."""
    joints = list(nominal.joints)
    rolling = [i for i, j in enumerate(joints) if j.type == "rolling"]
    out = {}
    if len(rolling) >= 2:
        a, b = rolling[1], rolling[2] if len(rolling) > 2 else rolling[0]
        swapped = joints.copy()
        swapped[a], swapped[b] = replace(joints[b], a=joints[a].a), replace(joints[a], a=joints[b].a)
        out[f"joints {a} and {b} swapped (link lengths kept in place)"] = replace(nominal, joints=tuple(swapped))
        with_off = [i for i in rolling if joints[i].theta_off != 0.0]
        if with_off:
            moved = joints.copy()
            src, dst = with_off[-1], rolling[0]
            moved[dst] = replace(moved[dst], theta_off=joints[src].theta_off)
            moved[src] = replace(moved[src], theta_off=0.0)
            out[f"θ_off moved from joint {src} to joint {dst}"] = replace(nominal, joints=tuple(moved))
        parallel = joints.copy()
        parallel[rolling[1]] = replace(parallel[rolling[1]], alpha=0.0)
        out[f"joint {rolling[1]}'s axis made parallel to the one before (α = 0)"] = replace(nominal,
                                                                                       joints=tuple(parallel))
    return out


def solve_rate(model: bytes, where: str, inst: Instrument, n: int, seed: int) -> dict[str, float]:
    policy = OnnxPolicy.from_bytes(model, inst, where, check_family=False)
    solver = PolicySolver(policy, policy.formulation, inst, policy.info.model_id,
                          FusedLoop(inst, policy.formulation, policy.session, policy.data))
    rng = np.random.default_rng(seed)
    ok, steps, outside = 0, [], 0
    for _ in range(n):
        target = inst.fk(inst.random_q(rng))
        r = solver.solve(target, inst.random_q(rng))
        pos, ori = pose_errors(inst, r.q, target)
        ok += int(pos <= 0.01 and ori <= 0.01)
        steps.append(r.steps)
        outside += int(not np.all(inst.within_limits(r.path)))
    return {"success": ok / n, "steps_median": float(np.median(steps)), "limit_violations": outside}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=None, help="ONNX policy (default: the shipped one for it)")
    parser.add_argument("--instrument", default=None, help="nominal description (default: Table I)")
    parser.add_argument("--targets", type=int, default=300)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--members", type=int, default=50, help="random members of the family to solve as well")
    parser.add_argument("--out", type=Path, default=Path("experiments/results/family_sweep"))
    args = parser.parse_args()
    nominal = load_description(args.instrument)
    path = args.model or model_for(Instrument(nominal))
    data = path.read_bytes()
    family = OnnxPolicy.from_bytes(data, Instrument(nominal), str(path)).info.family
    base = parameters(nominal)
    rows = []
    began = time.perf_counter()
    for label, names in groups(base).items():
        for scale in SCALES:
            desc = InstrumentFamily.exact(nominal).with_parameters({k: base[k] * scale for k in names})
            r = solve_rate(data, str(path), Instrument(desc), args.targets, args.seed)
            rows.append({"parameter": label, "change": scale, "kind": "scale", "inside": family.contains(desc), **r})
            print(f"{label:26s} ×{scale:<5g} {'in ' if rows[-1]['inside'] else 'out'} {r['success']:7.2%} "
                  f"steps {r['steps_median']:.0f}", flush=True)
    thetas = [k for k in base if k.endswith(".theta")]
    for offset in OFFSETS_RAD:
        desc = InstrumentFamily.exact(nominal).with_parameters({k: base[k] + offset for k in thetas})
        r = solve_rate(data, str(path), Instrument(desc), args.targets, args.seed)
        rows.append({"parameter": "θ offset on every joint", "change": offset, "kind": "offset_rad",
                     "inside": family.contains(desc), **r})
        print(f"θ offset {offset:+.3f} rad {'in ' if rows[-1]['inside'] else 'out'} {r['success']:7.2%}", flush=True)
    others = []
    for label, desc in other_structures(nominal).items():  # what falls outside: the structure changed
        r = solve_rate(data, str(path), Instrument(desc), args.targets, args.seed)
        others.append({"structure": label, **r})
        print(f"{label:50s} {r['success']:7.2%}", flush=True)
    members = []
    rng = np.random.default_rng(args.seed + 1000)
    for i in range(args.members):  # random members of the family: every parameter drawn at once
        desc = family.sample(rng)
        r = solve_rate(data, str(path), Instrument(desc), args.targets, args.seed + i)
        members.append(r)
    if members:
        rate = float(np.mean([m["success"] for m in members]))
        worst = min(m["success"] for m in members)
        print(f"{args.members} random members of the family: {rate:.3%} within 0.01 mm and 0.01° "
              f"(worst member {worst:.2%})", flush=True)
    wall = time.perf_counter() - began
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "family_sweep.json").write_text(json.dumps({"model": path.name, "instrument": nominal.name,
                                                            "targets": args.targets, "seed": args.seed,
                                                            "wall_s": wall, "rows": rows, "members": members,
                                                            "other_structures": others},
                                                           indent=2) + "\n")
    table = markdown(rows, nominal.name, path.name, args.targets)
    if members:
        table += (f"\n{len(members)} random members of the family (every parameter drawn at once, seed "
                  f"{args.seed + 1000}), {args.targets} targets each: **{100 * rate:.2f} %** within 0.01 mm and 0.01° "
                  f"({sum(round(m['success'] * args.targets) for m in members)} of {len(members) * args.targets}), "
                  f"worst member {100 * worst:.1f} %, joint limit violations "
                  f"{sum(m['limit_violations'] for m in members)}.\n")
    if others:
        table += ("\nOther structures of the same joint count (outside any family of this one, which the service "
                  "refuses by its structure check; solved here with the check off):\n\n| structure | success % |\n"
                  "|---|---|\n" + "".join(f"| {o['structure']} | {100 * o['success']:.1f} |\n" for o in others))
    (args.out / "family_sweep.md").write_text(table)
    plot(rows, args.out / "family_sweep.png", f"{path.name} on {nominal.name}: zero-shot, {args.targets} targets each")
    print(table)
    print(f"wrote {args.out}/family_sweep.md, .json, .png ({wall:.0f} s)")


def markdown(rows: list[dict], instrument: str, model: str, n: int) -> str:
    changes = sorted({r["change"] for r in rows if r["kind"] == "scale"})
    lines = [f"Zero-shot success within 0.01 mm and 0.01° of `{model}` on `{instrument}` with one parameter "
             f"changed ({n} random reachable targets from random starts per cell; *italic*: outside the model's "
             "family, which the service refuses).", "",
             "| parameter | " + " | ".join(f"×{c:g}" for c in changes) + " |",
             "|---|" + "---|" * len(changes)]
    for label in dict.fromkeys(r["parameter"] for r in rows if r["kind"] == "scale"):
        cells = []
        for c in changes:
            r = next(x for x in rows if x["parameter"] == label and x["change"] == c)
            text = f"{100 * r['success']:.1f}"
            cells.append(text if r["inside"] else f"*{text}*")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    offsets = [r for r in rows if r["kind"] == "offset_rad"]
    lines += ["", "| θ offset on every joint, rad | " + " | ".join(f"{r['change']:+g}" for r in offsets) + " |",
              "|---|" + "---|" * len(offsets),
              "| success % | " + " | ".join(f"{100 * r['success']:.1f}" if r["inside"] else
                                            f"*{100 * r['success']:.1f}*" for r in offsets) + " |"]
    violations = sum(r["limit_violations"] for r in rows)
    lines += ["", f"Joint limit violations in every path: {violations}."]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [3, 1]})
    for label in dict.fromkeys(r["parameter"] for r in rows if r["kind"] == "scale"):
        pts = [r for r in rows if r["parameter"] == label]
        ax.plot([r["change"] for r in pts], [100 * r["success"] for r in pts], marker="o", ms=3, label=label)
    ax.axvspan(0.75, 1.25, color="0.9", zorder=0, label="the family (±25 %)")
    ax.set_xlabel("scale of the parameter")
    ax.set_ylabel("% within 0.01 mm and 0.01°")
    ax.legend(fontsize=7, loc="lower left")
    low = min(r["success"] for r in rows)
    bottom = min(90.0, 100 * low - 2)
    ax.set_ylim(bottom, 100.5)
    offsets = [r for r in rows if r["kind"] == "offset_rad"]
    bx.plot([r["change"] for r in offsets], [100 * r["success"] for r in offsets], marker="o", ms=3)
    bx.axvspan(-0.02, 0.02, color="0.9", zorder=0)
    bx.set_xlabel("θ offset on every joint, rad")
    bx.set_ylim(bottom, 100.5)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
