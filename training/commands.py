"""``endo-ik train`` and ``endo-ik export``: the training package's subcommands of the ``endo-ik`` command.

They join the command line through the entry point group ``endo_ik.commands`` (pyproject.toml), which
:mod:`service.cli` reads when it builds its parser, so that the service imports no training code.
This module imports no training extra: torch, stable-baselines3 and onnx are imported when a command
runs, and a missing one ends the command with one line naming what to install (exit code 2).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

TRAIN_EXTRA = "endo-ik[train]"
USAGE_ERROR = 2  # the command line's exit code for a command that cannot run as asked


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``train`` and ``export`` to the ``endo-ik`` command's subparsers."""
    tr = sub.add_parser("train", help="train a PPO policy with the tolerance curriculum")
    tr.add_argument("--config", default="shipped",
                    help="config JSON, or a preset name (training/configs/: shipped, position, fast, ...)")
    tr.add_argument("--out", type=Path, default=Path("runs"), help="runs folder (default runs/)")
    tr.add_argument("--name", default=None, help="run name (default: the config's)")
    tr.add_argument("--instrument", type=Path, default=None, metavar="FILE",
                    help="instrument description JSON to train for (default: the config's, else the shipped one); "
                         "the config's spread makes the family around it")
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
    ex.add_argument("--restarts", type=int, default=None, metavar="N",
                    help="the model's best-effort restarts (formulation.restarts), a serving setting training does not "
                         "read; with RUN an exported .onnx, rewrite that file's restarts alone (the weights untouched)")
    ex.set_defaults(func=_cmd_export)


def _fail(command: str, message: str) -> int:
    print(f"endo-ik {command}: {message}", file=sys.stderr)
    return USAGE_ERROR


def _missing_extra(command: str, err: ModuleNotFoundError) -> int:
    return _fail(command, f"needs the training extras ({err.name or err} is not installed): "
                          f"pip install '{TRAIN_EXTRA}'")


def _cmd_train(args: argparse.Namespace) -> int:
    try:
        from training.train import NoCheckpoint, train
    except ModuleNotFoundError as err:
        return _missing_extra("train", err)
    from training.config import load_config, with_overrides

    try:
        config = with_overrides(load_config(args.config), args.set)
    except (OSError, ValueError) as err:  # no such file or preset, not JSON, an unknown key
        return _fail("train", str(err))
    if args.instrument is not None:
        config = replace(config, instrument=replace(config.instrument, description=str(args.instrument)))
        try:
            config.instrument.load()
        except (OSError, ValueError) as err:  # no such file, not JSON, a field the format refuses
            return _fail("train", f"--instrument {args.instrument}: {err}")
    if args.timesteps is not None:
        config = replace(config, total_timesteps=args.timesteps)
    if args.name is not None:
        config = replace(config, name=args.name)
    if args.seed is not None:
        config = replace(config, seed=args.seed)
    try:
        run_dir = train(config, args.out, resume=args.resume, progress=not args.no_progress)
    except NoCheckpoint as err:
        return _fail("train", str(err))
    print(f"trained {run_dir}: model.zip, progress.csv, learning_curve.png, summary.json")
    if args.export is not None:
        return _export("train", run_dir / "model.zip", args.export, run_dir)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    run_dir = args.run
    if run_dir.suffix == ".onnx":  # an exported model: its restarts rewritten
        if args.restarts is None:
            return _fail("export", f"{run_dir} is a model: give --restarts N to rewrite its restarts")
        try:
            from training.export import with_restarts
        except ModuleNotFoundError as err:
            return _missing_extra("export", err)
        if not run_dir.exists():
            return _fail("export", f"no {run_dir}")
        try:
            sha = with_restarts(run_dir, args.out, args.restarts)
        except ValueError as err:
            return _fail("export", str(err))
        print(f"wrote {args.out} (sha256 {sha[:12]}…): {run_dir} with restarts {args.restarts}")
        return 0
    model_zip = args.checkpoint or run_dir / "model.zip"
    return _export("export", model_zip, args.out, run_dir, args.restarts)


def _export(command: str, model_zip: Path, out: Path, run_dir: Path | None, restarts: int | None = None) -> int:
    try:
        from training.export import export, with_restarts
    except ModuleNotFoundError as err:
        return _missing_extra(command, err)
    for needed in (model_zip, *([run_dir / "config.json"] if run_dir is not None else [])):
        if not needed.exists():
            return _fail(command, f"no {needed}")
    meta = export(model_zip, out, run_dir)
    if restarts is not None:
        meta["sha256"] = with_restarts(out, out, restarts)
    print(f"exported {out} (sha256 {meta['sha256'][:12]}…, parity max |Δ| {meta['parity_max_abs_diff']:.2e} "
          f"on {meta['endo_ik.parity_observations']} observations)")
    return 0
