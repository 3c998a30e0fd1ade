"""Measure what step size the shipped configuration needs: train it at several, evaluate each the same way.

    python experiments/step_size_sweep.py [--sizes 0.01,0.02,0.05,0.1] [--timesteps 3000000] [--out runs/sweep]

Each run is the shipped preset with only ``formulation.step_size_rad`` changed (and the budget), then
``endo-ik eval --solvers policy --targets 2000 --seed 1``. Prints and writes a markdown table.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from service.core.kinematics import Instrument
from service.solvers.policy import PolicySolver
from service.tools.evaluate import evaluate
from training.config import load_config, with_overrides
from training.export import export
from training.train import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="0.01,0.02,0.05,0.1")
    parser.add_argument("--timesteps", type=int, default=3_000_000)
    parser.add_argument("--out", type=Path, default=Path("runs/sweep"))
    parser.add_argument("--table", type=Path, default=None)
    args = parser.parse_args()
    rows = ["| step_size_rad (°) | curriculum level reached (mm / °) | reachable: success 0.01 mm & 0.01° | "
            "median / p95 steps | scaled: pos. median / p95 mm | orient. median / p95 ° |", "|---|---|---|---|---|---|"]
    for size in (float(s) for s in args.sizes.split(",")):
        name = f"step_{size:g}"
        cfg = replace(with_overrides(load_config("shipped"), [f"formulation.step_size_rad={size}"]), name=name,
                      total_timesteps=args.timesteps)
        run = train(cfg, args.out, progress=False)
        export(run / "model.zip", run / "policy.onnx", run)
        summary = json.loads((run / "summary.json").read_text())
        ev = evaluate([PolicySolver.load(run / "policy.onnx", Instrument.default())], 2000, 1, run / "eval",
                      progress=False)["solvers"]["policy"]
        r, s = ev["reachable"], ev["scaled"]
        level = summary["tolerance"]
        rows.append(f"| {size:g} ({size * 57.29578:.2f}°) | {level[0]:g} / {level[1]:g} | "
                    f"{100 * r['success_rate']['0.01mm_0.01deg']:.2f} % | {r['steps']['median']:.0f} / "
                    f"{r['steps']['p95']:.0f} | {s['position_error_mm']['median']:.2f} / "
                    f"{s['position_error_mm']['p95']:.2f} | {s['orientation_error_deg']['median']:.2f} / "
                    f"{s['orientation_error_deg']['p95']:.1f} |")
        print(rows[-1], flush=True)
    table = "\n".join(rows) + "\n"
    print(table)
    if args.table:
        args.table.write_text(table)


if __name__ == "__main__":
    main()
