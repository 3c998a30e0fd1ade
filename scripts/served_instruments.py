"""Instruments a user brings, served from their description alone (no model argument) over Zenoh, and checked.

Three kinds of instrument, each as a named one and two held out (other numbers of the same kind, drawn from a
seed): Table I recalibrated with a wrist roll of about ±π; a 7-joint rolling snake (a 35 mm insertion, five rolling
bends of ±0.7 rad, a roll of ±3.1 rad); a 5-joint revolute wrist (an insertion, three revolute bends of ±1 rad, a
roll of ±1.4 rad). For each: which model serves it and how (:func:`service.solvers.acceptance.accept`: by its family
or by measurement, with the figure and the time); then one service serving all of them (``endo-ik serve
--settings``, no ``model`` anywhere), ``--targets`` reachable targets each put to ``…/solve`` from random starts,
every answer checked by the numpy forward kinematics (within 0.01 mm and 0.01°, every joint inside its limits);
each instrument's status (its acceptance); the recording replayed and checked.

    python scripts/served_instruments.py --out docs/results/acceptance [--targets 2000]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from service.core.description import InstrumentDescription, load_description
from service.core.kinematics import Instrument, orientation_error_deg, position_error_mm
from service.core.structure import rest_axes
from service.edge.wire import pack, pose_fields
from service.solvers.acceptance import accept, measure
from service.tools import spawn
from service.tools.replay import ReplaySolvers, ReplayTolerance, replay
from training.structures import random_structure

TOLERANCE_MM, TOLERANCE_DEG = 0.01, 0.01


def _with_limits(desc: InstrumentDescription, name: str, insertion_mm: float | None, bend: float | None,
                 roll: float, scale: float = 1.0) -> InstrumentDescription:
    """``desc`` renamed, its bends at ±``bend`` (``None``: as they are), its rolls at ±``roll``, its insertion to
    ``insertion_mm`` (``None``: as it is, scaled), every length times ``scale``."""
    axes = rest_axes(Instrument(desc)) or []
    joints = []
    for joint, axis in zip(desc.joints, axes, strict=True):
        j = replace(joint, a=joint.a * scale, d=joint.d * scale, rolling_radius=joint.rolling_radius * scale)
        if axis == "insertion":
            j = replace(j, upper=insertion_mm if insertion_mm is not None else joint.upper * scale)
        elif axis == "roll" or bend is not None:
            limit = roll if axis == "roll" else bend
            j = replace(j, lower=-limit, upper=limit)
        joints.append(j)
    return replace(desc, name=name, joints=tuple(joints), tool_length=desc.tool_length * scale,
                   provenance=(("source", "scripts/served_instruments.py: an instrument of this kind, for the "
                                "acceptance study"),))


def _kind(axes: list[str], types: list[str], seed: int) -> InstrumentDescription:
    """The first random chain (``training/structures.py``) from ``seed`` with these joint types and rest axes."""
    rng = np.random.default_rng(seed)
    for _ in range(5000):
        desc = random_structure(rng, len(axes))
        if [j.type for j in desc.joints] == types and rest_axes(Instrument(desc)) == axes:
            return desc
    raise RuntimeError(f"no chain of {types} from seed {seed}")


def instruments() -> list[tuple[str, InstrumentDescription]]:
    """``(kind, description)``: the three named instruments, each followed by two held out of its kind."""
    table = load_description("i2snake-5dof")
    out = [("Table I, roll ±π", _with_limits(table, "i2snake-roll-3.1", None, None, 3.1)),
           ("Table I, roll ±π", _with_limits(table, "held-out-i2snake-roll-2.9", None, None, 2.9, scale=1.1)),
           ("Table I, roll ±π", _with_limits(table, "held-out-i2snake-roll-pi", None, None, np.pi, scale=0.9))]
    snake_axes = ["insertion", *["bend"] * 5, "roll"]
    snake_types = ["prismatic", *["rolling"] * 5, "revolute"]
    for seed, name, insertion, bend, roll in [(1, "snake-7-rolling", 35.0, 0.7, 3.1),
                                              (2, "held-out-snake-7-a", 30.0, 0.8, 2.9),
                                              (3, "held-out-snake-7-b", 40.0, 0.6, 3.14)]:
        base = _kind(snake_axes, snake_types, 100 + seed)
        out.append(("7-joint rolling snake", _with_limits(base, name, insertion, bend, roll)))
    wrist_axes = ["insertion", "bend", "bend", "bend", "roll"]
    wrist_types = ["prismatic", "revolute", "revolute", "revolute", "revolute"]
    for seed, name, bend, roll in [(1, "wrist-5-revolute", 1.0, 1.4), (2, "held-out-wrist-5-a", 1.2, 1.6),
                                   (3, "held-out-wrist-5-b", 0.9, 2.0)]:
        out.append(("5-joint revolute wrist", _with_limits(_kind(wrist_axes, wrist_types, 200 + seed), name, None,
                                                           bend, roll)))
    return out


def _solve(session: zenoh.Session, name: str, request: dict) -> dict:
    for reply in session.get(f"endo/ik/{name}/solve", payload=pack(request), timeout=30.0):
        body = reply.ok if reply.ok is not None else reply.err
        if body is not None:
            return dict(msgpack.unpackb(body.payload.to_bytes()))
    raise RuntimeError(f"{name}: no answer to {request['id']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--targets", type=int, default=2000, help="reachable targets per instrument over Zenoh")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="served-"))
    chosen = instruments()
    rows, settings = [], []
    for kind, desc in chosen:
        path = work / f"{desc.name}.json"
        path.write_text(json.dumps(desc.to_dict(), indent=1))
        t0 = time.perf_counter()
        a = accept(Instrument(desc))
        took = time.perf_counter() - t0
        m = a.measurement or measure(a.solver)  # a family's member measured all the same (validate --measure)
        rows.append({"kind": kind, "name": desc.name, "joints": desc.dof, "model": a.solver.model_id, "by": a.by,
                     "figure": m.figure(), "accept_s": took})
        print(f"{desc.name}: {a.by}, {a.solver.model_id}, {rows[-1]['figure']} ({took:.1f} s)", flush=True)
        settings.append({"name": desc.name.replace(".", "_"), "description": str(path)})
    (work / "settings.json").write_text(json.dumps({"instruments": settings}))
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    svc = spawn.start(work / "recordings", "--settings", str(work / "settings.json"),
                      instrument=settings[0]["name"], timeout_s=600.0)
    ready_s = time.perf_counter() - t0
    try:
        with zenoh.open(spawn.client_config(svc.port, "console")) as session:
            for row, (_, desc), entry in zip(rows, chosen, settings, strict=True):
                inst, name = Instrument(desc), entry["name"]
                q_goal, q_start = inst.random_q(rng, args.targets), inst.random_q(rng, args.targets)
                poses = inst.fk(q_goal)
                ok = outside = 0
                times = []
                for i in range(args.targets):
                    t = time.perf_counter()
                    r = _solve(session, name, {"id": f"{name}-{i}", **pose_fields(poses[i]),
                                               "seed": q_start[i].tolist()})
                    times.append(time.perf_counter() - t)
                    q = np.asarray(r.get("q", [np.nan] * inst.dof), dtype=float)
                    tip = inst.fk(q)
                    inside = bool(inst.within_limits(q))
                    outside += not inside
                    ok += (r.get("status") == "reached" and inside
                           and float(position_error_mm(tip, poses[i])) <= TOLERANCE_MM
                           and float(orientation_error_deg(tip, poses[i])) <= TOLERANCE_DEG)
                status = _solve_status(session, name)
                row.update(zenoh_reached=ok, zenoh_targets=args.targets, zenoh_outside=outside,
                           query_ms_p50=1e3 * float(np.median(times)), status_acceptance=status.get("acceptance"))
                print(f"{name}: {ok}/{args.targets} reached over Zenoh, {outside} outside the limits, status says "
                      f"{(status.get('acceptance') or {}).get('by')}", flush=True)
    finally:
        spawn.stop(svc)
    files = sorted((work / "recordings").glob("*.mcap"))
    replayed = replay(files, ReplaySolvers(), ReplayTolerance(), check=False)
    checked = replay(files, None, ReplayTolerance(), check=True)
    summary = {"ready_s": ready_s, "replay": replayed.counts(), "replay_problems": replayed.check_problems,
               "check_problems": len(checked.check_problems), "notes": replayed.instruments, "rows": rows}
    (args.out / "served.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    lines = ["# Instruments served from their description, over Zenoh", "",
             f"`python scripts/served_instruments.py --out {args.out} --targets {args.targets}`: one service serving "
             f"all nine (ready in {ready_s:.1f} s, every instrument's acceptance and warm-up included); "
             f"{args.targets} reachable targets each from random starts through `…/solve`, every answer checked by "
             "the numpy forward kinematics (0.01 mm, 0.01°, every joint inside its limits).", "",
             "*accepted by*: how serve chose its model (in-process, the time beside); *measured*: the acceptance "
             "measurement of that model (`endo-ik validate --measure`), made for every one, also those its family "
             "covers.", "",
             "| kind | instrument | joints | model | accepted by | measured | reached over Zenoh "
             "| outside limits | query p50 ms |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['kind']} | {r['name']} | {r['joints']} | {r['model']} | {r['by']} ({r['accept_s']:.1f} s) "
                     f"| {r['figure']} | {r['zenoh_reached']}/{r['zenoh_targets']} "
                     f"({100 * r['zenoh_reached'] / r['zenoh_targets']:.2f} %) | {r['zenoh_outside']} "
                     f"| {r['query_ms_p50']:.2f} |")
    c = replayed.counts()
    lines += ["", f"Replay of the recording: {c.get('requests', 0)} requests, {c.get('identical', 0)} identical, "
              f"{c.get('within', 0)} within tolerance, {c.get('changed', 0)} changed; acceptance problems: "
              f"{len(replayed.check_problems)}; `replay --check`: {len(checked.check_problems)} problems.", ""]
    lines += [f"- {n}" for n in replayed.instruments if "acceptance" in n or "measured" in n]
    (args.out / "served.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def _solve_status(session: zenoh.Session, name: str) -> dict:
    for reply in session.get(f"endo/ik/{name}/status", timeout=10.0):
        if reply.ok is not None:
            return dict(msgpack.unpackb(reply.ok.payload.to_bytes()))
    return {}


if __name__ == "__main__":
    sys.exit(main())
