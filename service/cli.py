"""The ``endo-ik`` command: argument parsing at the edge, each subcommand a function of its arguments.

Heavy imports (matplotlib, torch, zenoh) happen inside the subcommand that needs them, so that
``endo-ik --help`` is instant and the service never imports training code.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from service.kinematics import Instrument
from service.solver import Solver


def build_solvers(names: str, instrument: Instrument, model: Path | None = None) -> list[Solver]:
    """Solvers by comma-separated name: ``dls``, ``policy`` (the shipped model, or ``model``)."""
    from service.solver import DLSSolver

    solvers: list[Solver] = []
    for name in (n.strip() for n in names.split(",") if n.strip()):
        if name == "dls":
            solvers.append(DLSSolver(instrument))
        elif name == "policy":
            from service.solver import PolicySolver

            solvers.append(PolicySolver.load(model, instrument=instrument))
        else:
            raise SystemExit(f"--solvers: unknown solver {name!r}; expected a comma-separated list of dls, policy")
    if not solvers:
        raise SystemExit("--solvers: expected at least one solver name")
    return solvers


def _cmd_eval(args: argparse.Namespace) -> int:
    from training.evaluate import evaluate, markdown_table

    instrument = Instrument.from_file(args.instrument) if args.instrument else Instrument.default()
    solvers = build_solvers(args.solvers, instrument, args.model)
    summary = evaluate(solvers, args.targets, args.seed, args.out, progress=not args.no_progress)
    print(markdown_table(summary))
    if args.out is not None:
        print(f"wrote {args.out / 'eval.md'}, {args.out / 'eval.json'}, {args.out / 'eval_boxplot.png'}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from training.config import load_config, with_overrides
    from training.train import train

    config = with_overrides(load_config(args.config), args.set)
    if args.timesteps is not None:
        config = replace(config, total_timesteps=args.timesteps)
    if args.name is not None:
        config = replace(config, name=args.name)
    if args.seed is not None:
        config = replace(config, seed=args.seed)
    run_dir = train(config, args.out, resume=args.resume, progress=not args.no_progress)
    print(f"trained {run_dir}: model.zip, progress.csv, learning_curve.png, summary.json")
    if args.export is not None:
        return _export(run_dir / "model.zip", args.export, run_dir)
    return 0


def _export(model_zip: Path, out: Path, run_dir: Path | None) -> int:
    from training.export import export

    meta = export(model_zip, out, run_dir)
    print(f"exported {out} (sha256 {meta['sha256'][:12]}…, parity max |Δ| {meta['parity_max_abs_diff']:.2e} "
          f"on {meta['endo_ik.parity_observations']} observations)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    run_dir = args.run
    model_zip = args.checkpoint or run_dir / "model.zip"
    return _export(model_zip, args.out, run_dir)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="endo-ik", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("eval", help="the paper's evaluation protocol: solvers side by side on seeded targets")
    ev.add_argument("--solvers", default="dls", help="comma-separated solver names: dls, policy (default: dls)")
    ev.add_argument("--targets", type=int, default=10_000, help="number of targets, half reachable (default 10000)")
    ev.add_argument("--seed", type=int, default=1, help="seed of targets and start configurations (default 1)")
    ev.add_argument("--out", type=Path, default=None, help="folder for eval.md, eval.json, eval_boxplot.png")
    ev.add_argument("--model", type=Path, default=None, help="ONNX policy for solver 'policy' (default: shipped)")
    ev.add_argument("--instrument", type=Path, default=None, help="instrument description JSON (default: shipped)")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    ev.set_defaults(func=_cmd_eval)

    tr = sub.add_parser("train", help="train a PPO policy with the tolerance curriculum")
    tr.add_argument("--config", default="shipped", help="config JSON, or a preset name: shipped, paper")
    tr.add_argument("--out", type=Path, default=Path("runs"), help="runs folder (default runs/)")
    tr.add_argument("--name", default=None, help="run name (default: the config's)")
    tr.add_argument("--timesteps", type=int, default=None, help="override total_timesteps")
    tr.add_argument("--seed", type=int, default=None, help="override the seed")
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. formulation.step_size_rad=0.02 (repeatable)")
    tr.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    tr.add_argument("--export", type=Path, default=None, help="export the trained actor to this ONNX file")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_cmd_train)

    ex = sub.add_parser("export", help="export a trained run's deterministic actor to ONNX (with parity check)")
    ex.add_argument("run", type=Path, help="run folder (holds config.json, summary.json, model.zip)")
    ex.add_argument("--checkpoint", type=Path, default=None, help="a checkpoint .zip instead of model.zip")
    ex.add_argument("--out", type=Path, default=Path("service/data/policy.onnx"), help="ONNX file to write")
    ex.set_defaults(func=_cmd_export)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
