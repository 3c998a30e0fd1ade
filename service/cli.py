"""The ``endo-ik`` command: argument parsing at the edge, each subcommand a function of its arguments.

Heavy imports (matplotlib, torch, zenoh) happen inside the subcommand that needs them, so that
``endo-ik --help`` is instant and the service never imports training code.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from service.core.kinematics import Instrument
from service.solvers.registry import build_solvers


def _cmd_eval(args: argparse.Namespace) -> int:
    from service.tools.evaluate import evaluate, markdown_table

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


def _cmd_serve(args: argparse.Namespace) -> int:
    import logging
    import os
    from dataclasses import replace

    from service.edge.app import serve
    from service.edge.config import DEFAULT_LISTEN, InstrumentSpec, ServiceConfig, ZenohSettings, default_recordings

    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    config_file = args.config or (Path(os.environ["ZENOH_CONFIG"]) if os.environ.get("ZENOH_CONFIG") else None)
    listen = tuple(args.listen) if args.listen else ((DEFAULT_LISTEN,) if config_file is None else ())
    try:
        config = ServiceConfig(
            prefix=args.prefix,
            instruments=tuple(replace(spec, polish=spec.name in args.polish or "all" in args.polish)
                              for spec in (InstrumentSpec.parse(t) for t in (args.instrument or ["left"]))),
            recordings=args.recordings or default_recordings(),
            zenoh=ZenohSettings(mode=args.mode, listen=listen, connect=tuple(args.connect or ()),
                                config_file=config_file, scout=args.scout),
            flush_seconds=args.flush_seconds, rotate_bytes=args.rotate_mb * 1024 * 1024,
            rotate_seconds=args.rotate_minutes * 60.0, instrument_description=args.description,
            viz=args.viz,
        )
    except ValueError as err:
        raise SystemExit(str(err)) from None
    return serve(config)


def _client_settings(args: argparse.Namespace):  # -> ClientSettings
    from service.edge.client import ClientSettings

    return ClientSettings(connect=tuple(args.connect or ["tcp/127.0.0.1:7447"]), prefix=args.prefix,
                          instrument=args.instrument, timeout_s=args.timeout)


def _cmd_client(args: argparse.Namespace) -> int:
    import json
    import time

    from service.edge.client import solve

    request: dict = {"id": args.id or f"cli-{time.time_ns()}"}
    if args.matrix is not None:
        request["matrix"] = [args.matrix[i:i + 4] for i in range(0, 16, 4)]
    elif args.position is not None:
        request["position"] = args.position
        request["orientation"] = args.orientation or [0.0, 0.0, 1.0, 0.0]
    else:
        raise SystemExit("client: give --position X Y Z [--orientation QX QY QZ QW] or --matrix (16 numbers, rows)")
    if args.seed is not None:
        request["seed"] = args.seed
    if args.allow_approximate:
        request["allow_approximate"] = True
    result, commands = solve(_client_settings(args), request, query=args.query)
    for c in commands:
        print("joints", json.dumps(c))
    if result is None:
        print(f"no result within {args.timeout} s: is the service running and reachable at {args.connect}?")
        return 2
    print("result", json.dumps(result, indent=2))
    return 0 if result["status"] in ("reached", "unreachable") else 1


def _cmd_health(args: argparse.Namespace) -> int:
    from service.edge.client import health

    ok, text = health(_client_settings(args))
    print(("healthy: " if ok else "unhealthy: ") + text)
    return 0 if ok else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    import json

    from service.tools.bench import bench_service, service_table, write

    if args.what in ("solvers", "all"):
        from service.tools.bench import bench_solvers, solvers_plot, solvers_table

        solver_results = bench_solvers(n=args.targets, seed=args.seed, passes=args.passes)
        table = solvers_table(solver_results)
        print(table)
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "bench_solvers.json").write_text(json.dumps(solver_results, indent=2) + "\n")
            (args.out / "bench_solvers.md").write_text(table)
            solvers_plot(solver_results, args.out / "bench_solvers.png")
    if args.what in ("service", "all"):
        connect = args.connect[0] if args.connect else None
        results = bench_service(n=args.n, connect=connect, seed=args.seed)
        write(results, service_table(results), args.out)
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from service.solvers.policy import PolicySolver
    from service.tools.replay import ReplayTolerance, UnreadableRecording, replay, write_json

    paths = []
    for p in args.recordings:
        paths += sorted(p.glob("*.mcap")) if p.is_dir() else [p]
    if not paths:
        print("replay: no recordings given or found")
        return 2
    if args.export_foxglove is not None:
        from service.tools.foxglove_export import export_foxglove

        if len(paths) != 1:
            raise SystemExit("--export-foxglove: give exactly one recording")
        added = export_foxglove(paths[0], args.export_foxglove)
        print(f"wrote {args.export_foxglove}: the recording and {added} viewer messages (open it in Foxglove)")
        return 0
    solver = None if args.check else PolicySolver.load(args.model)
    tol = ReplayTolerance(q=args.tol_q, position_mm=args.tol_position_mm, orientation_deg=args.tol_orientation_deg,
                          steps=args.tol_steps)
    try:
        report = replay(paths, solver, tol, check=args.check, progress=not args.no_progress)
    except UnreadableRecording as err:
        print(f"replay: cannot read {err}")
        return 2
    print(report.text(), end="")
    if args.json is not None:
        write_json(report, args.json)
    return 1 if report.regression else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="endo-ik",
        description="Inverse kinematics of the 5-DOF i²Snake instrument with a learned PPO policy, served over "
                    "Zenoh and recorded to MCAP. Units: mm and rad.")
    sub = parser.add_subparsers(dest="command", required=True)

    sv = sub.add_parser("serve", help="serve IK over Zenoh (default: a peer on tcp/127.0.0.1:7447, shipped model)")
    sv.add_argument("--instrument", action="append", metavar="NAME[=MODEL]",
                    help="instrument id (and its ONNX model); repeat for several (default: left)")
    sv.add_argument("--prefix", default="endo/ik", help="key prefix (default endo/ik)")
    sv.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint (repeatable)")
    sv.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    sv.add_argument("--mode", default="peer", choices=("peer", "client", "router"), help="Zenoh mode (default peer)")
    sv.add_argument("--config", type=Path, default=None, help="Zenoh JSON5 config file (default: $ZENOH_CONFIG)")
    sv.add_argument("--scout", action="store_true", help="allow multicast scouting (off by default)")
    sv.add_argument("--recordings", type=Path, default=None,
                    help="MCAP folder (default $ENDO_IK_RECORDINGS or recordings/)")
    sv.add_argument("--flush-seconds", type=float, default=1.0, help="recording flush period (default 1 s)")
    sv.add_argument("--rotate-mb", type=int, default=256, help="start a new recording past this size (default 256)")
    sv.add_argument("--rotate-minutes", type=float, default=60.0, help="start a new recording past this age")
    sv.add_argument("--description", type=Path, default=None, help="instrument description JSON (default: shipped)")
    sv.add_argument("--polish", action="append", default=[], metavar="INSTRUMENT",
                    help="polish this instrument's reached solves to ~1e-6 mm and its best efforts to the bounded "
                         "optimum (repeatable; 'all' for every one)")
    sv.add_argument("--viz", default="off", choices=("final", "steps", "off"),
                    help="Foxglove channels: the final configuration of each request, every path step, "
                         "or none (default: off, they cost solve time; see README)")
    sv.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    sv.set_defaults(func=_cmd_serve)

    def zenoh_client_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--connect", action="append", metavar="ENDPOINT", help="default tcp/127.0.0.1:7447")
        p.add_argument("--prefix", default="endo/ik")
        p.add_argument("--instrument", default="left")
        p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (default 5)")

    cl = sub.add_parser("client", help="publish (or --query) one target, print its joint commands and result")
    cl.add_argument("--position", type=float, nargs=3, metavar=("X", "Y", "Z"), help="target position, mm")
    cl.add_argument("--orientation", type=float, nargs=4, metavar=("QX", "QY", "QZ", "QW"),
                    help="unit quaternion, scalar last (default 0 0 1 0: the straight instrument's tip)")
    cl.add_argument("--matrix", type=float, nargs=16, help="4x4 pose, rows, mm")
    cl.add_argument("--seed", type=float, nargs=5, help="start configuration: mm, then rad")
    cl.add_argument("--id", default=None)
    cl.add_argument("--allow-approximate", action="store_true", help="command an unreachable target's best effort")
    cl.add_argument("--query", action="store_true", help="use the solve queryable instead of a put on target")
    zenoh_client_options(cl)
    cl.set_defaults(func=_cmd_client)

    he = sub.add_parser("health", help="exit 0 when the service is alive and answering")
    zenoh_client_options(he)
    he.set_defaults(func=_cmd_health)

    be = sub.add_parser("bench", help="benchmarks that print tables: solvers side by side, latency over Zenoh")
    be.add_argument("what", choices=("solvers", "service", "all"),
                    help="solvers: every solver on the protocol's targets; service: latency over Zenoh; all: both")
    be.add_argument("--n", type=int, default=300, help="service: requests per case (default 300)")
    be.add_argument("--targets", type=int, default=2000, help="solvers: protocol targets (default 2000)")
    be.add_argument("--passes", type=int, default=3,
                    help="solvers: passes over the targets; a target's time is the fastest of its passes (default 3)")
    be.add_argument("--seed", type=int, default=1)
    be.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="a running service (default: start one on a free loopback port)")
    be.add_argument("--out", type=Path, default=None, help="folder for bench_service.md and .json")
    be.set_defaults(func=_cmd_bench)

    rp = sub.add_parser("replay", help="re-solve recorded requests with today's model (or --check the recording)")
    rp.add_argument("recordings", type=Path, nargs="+", help="MCAP files or folders of them")
    rp.add_argument("--model", type=Path, default=None, help="ONNX policy (default: shipped)")
    rp.add_argument("--check", action="store_true", help="verify the recording's own claims, without re-solving")
    rp.add_argument("--tol-q", type=float, default=1e-6, help="joint difference that still matches (default 1e-6)")
    rp.add_argument("--tol-position-mm", type=float, default=1e-6)
    rp.add_argument("--tol-orientation-deg", type=float, default=1e-6)
    rp.add_argument("--tol-steps", type=int, default=0, help="path length difference that still matches")
    rp.add_argument("--json", type=Path, default=None, help="write the report as JSON")
    rp.add_argument("--export-foxglove", type=Path, default=None, metavar="OUT.mcap",
                    help="write a copy of the recording with Foxglove channels (3D frames, poses, plots) derived")
    rp.add_argument("--no-progress", action="store_true")
    rp.set_defaults(func=_cmd_replay)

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
