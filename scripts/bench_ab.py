"""A/B of `endo-ik bench all`: another checkout of endo-ik (A, e.g. a `git worktree` of an older commit) against
this one (B), alternating in one run, so that both sides see the same machine; prints the key figures side by side.

    git worktree add --detach /tmp/before <commit>
    python scripts/bench_ab.py --before /tmp/before --rounds 2 --out results/ab
    python scripts/bench_ab.py --before /tmp/before --what solvers --rounds 6 --out results/ab -- --targets 600

A side's code is chosen by ``PYTHONPATH`` (its folder first), the interpreter is this one; each round
runs A then B. A figure's value per side is the median over its rounds; B / A below 1 is faster. On a machine whose
speed drifts over minutes, many short rounds of one bench (``--what solvers``, fewer ``--targets``) keep A and B
closer in time than two rounds of ``all``; the DLS row (numpy, the same code on both sides when it did not change) shows
what the drift alone does.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from statistics import median
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

FIGURES: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = [
    # (label, path in bench_solvers.json, path in bench_service.json)
    ("policy, reachable half: p50 µs", ("solvers", "policy", "reachable", "time_us", "p50"), ()),
    ("policy, reachable half: p99 µs", ("solvers", "policy", "reachable", "time_us", "p99"), ()),
    ("policy, scaled half: p50 µs", ("solvers", "policy", "scaled", "time_us", "p50"), ()),
    ("policy+polish, reachable half: p50 µs", ("solvers", "policy+polish", "reachable", "time_us", "p50"), ()),
    ("dls, reachable half: p50 µs", ("solvers", "dls", "reachable", "time_us", "p50"), ()),
    ("teleoperation, policy: p50 µs", ("teleoperation", "solvers", "policy", "time_us", "p50"), ()),
    ("service: bare Zenoh round trip p50 µs", (), ("zenoh_round_trip_us", "p50")),
    ("service: teleoperation target→result p50 µs", (), ("teleoperation_target_to_result_us", "p50")),
    ("service: teleoperation solve p50 µs", (), ("teleoperation_solve_us", "p50")),
    ("service: random target→result p50 µs", (), ("random_target_to_result_us", "p50")),
    ("service: random solve p50 µs", (), ("random_solve_us", "p50")),
]


def _get(data: dict[str, Any], path: tuple[str, ...]) -> float:
    value: Any = data
    for key in path:
        value = value[key]
    return float(value)


def figures(folder: Path) -> dict[str, float]:
    found = {name: folder / f"bench_{name}.json" for name in ("solvers", "service")}
    data = {name: json.loads(path.read_text()) for name, path in found.items() if path.exists()}
    out = {label: _get(data["solvers"], s) if s else _get(data["service"], z) for label, s, z in FIGURES
           if ("solvers" if s else "service") in data}
    if "service" not in data:
        return out
    service = data["service"]
    for case in ("teleoperation", "random"):  # what the service adds to the solve, in bare round trips
        rt = _get(service, ("zenoh_round_trip_us", "p50"))
        over = _get(service, (f"{case}_target_to_result_us", "p50")) - _get(service, (f"{case}_solve_us", "p50"))
        out[f"service: {case} overhead (target→result − solve) p50 µs"] = over
        out[f"service: {case} overhead, bare round trips"] = over / rt
    return out


def table(a: list[dict[str, float]], b: list[dict[str, float]]) -> str:
    lines = [f"| figure | A (median of {len(a)}) | B (median of {len(b)}) | B / A | A per round | B per round |",
             "|---|---|---|---|---|---|"]
    for label in a[0]:
        va, vb = median(r[label] for r in a), median(r[label] for r in b)
        each = (" / ".join(f"{r[label]:.3g}" for r in a), " / ".join(f"{r[label]:.3g}" for r in b))
        lines.append(f"| {label} | {va:.4g} | {vb:.4g} | {vb / va:.2f} | {each[0]} | {each[1]} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", type=Path, required=True, help="side A: a checkout of endo-ik")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="folder: each run's bench output, ab.md")
    parser.add_argument("--reuse", action="store_true", help="only tabulate the runs already in --out")
    parser.add_argument("--what", default="all", choices=("solvers", "service", "all"), help="the bench to run")
    parser.add_argument("bench_args", nargs="*", help="after --: options for `endo-ik bench` (--targets 600)")
    args = parser.parse_args(argv)
    sides = {"A": str(args.before.resolve()), "B": str(ROOT)}
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.reuse:
        for k in range(1, args.rounds + 1):
            for side, path in sides.items():
                out = args.out / f"{side}-{k}"
                env = {**os.environ, "PYTHONPATH": path}
                began = time.monotonic()
                subprocess.run([sys.executable, "-m", "service.cli", "bench", args.what, "--out", str(out.resolve()),
                                *args.bench_args],
                               env=env, check=True, cwd=args.out, stdout=subprocess.DEVNULL)
                print(f"round {k} {side}: {time.monotonic() - began:.0f} s", flush=True)
    runs = {side: [figures(p) for p in sorted(args.out.glob(f"{side}-*"))] for side in sides}
    text = table(runs["A"], runs["B"])
    (args.out / "ab.md").write_text(f"A = {sides['A']}, B = {sides['B']}\n\n" + text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
