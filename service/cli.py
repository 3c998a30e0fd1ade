"""The ``endo-ik`` command: argument parsing at the edge, each subcommand a function of its arguments.

Heavy imports (matplotlib, torch) happen inside the subcommand that needs them, so that
``endo-ik --help`` is quick. The defaults and help texts of ``serve``, ``client`` and ``health`` are
the defaults of the configuration's dataclasses (:mod:`service.edge.config`).

Other packages add subcommands through the entry point group :data:`COMMANDS_GROUP`: each entry
point is a function ``add(subparsers)`` that adds its parsers with a ``func(args) -> int`` (the exit
code) as their default, and reports its own failures as one line on stderr and a non-zero code. The
training package contributes ``train`` and ``export`` so (``training/commands.py``, pyproject.toml),
and the product imports no training code.

A command's expected failures (a bad option or setting, a service it cannot reach) end it with one
line on stderr and exit code 2, not a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import replace
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, TypeVar

from service.core.description import resolve_description, shipped_descriptions
from service.core.goals import GOALS, PREFERENCES
from service.core.kinematics import Instrument
from service.edge.config import (
    DEFAULT_INSTRUMENT,
    DEFAULT_LISTEN,
    DEFAULT_RECORDINGS,
    RECORDINGS_ENV,
    VIZ_MODES,
    ZENOH_CONFIG_ENV,
    ClientSettings,
    InstrumentSettings,
    ServiceConfig,
    SettingsError,
)
from service.edge.zenoh_config import MODES
from service.solvers.registry import SOLVER_NAMES, build_solvers

COMMANDS_GROUP = "endo_ik.commands"
MIB = 1024 * 1024
T = TypeVar("T")


class CommandError(Exception):
    """An expected failure of a command: printed as one line, the command exits with ``code``."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def _given(obj: T, **values: Any) -> T:
    """``obj`` with the values that were given (not ``None``) replaced."""
    return replace(obj, **{k: v for k, v in values.items() if v is not None})  # type: ignore[type-var]


def _instrument(given: str | None) -> Instrument:
    """The instrument of ``--instrument`` (a description file or a shipped one's name; ``None``: Table I).

    :raises CommandError: for a file that is missing or a description that is not valid, naming the field.
    """
    try:
        return Instrument.from_file(resolve_description(given))
    except (OSError, ValueError) as err:
        raise CommandError(f"--instrument: {err}") from None


def _write_report(out: Path, stem: str, table: str, summary: dict) -> list[str]:
    """``out/STEM.md`` (the table) and ``out/STEM.json`` (the summary), ``out`` made if missing; their paths."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(table)
    (out / f"{stem}.json").write_text(json.dumps(summary, indent=2) + "\n")
    return [str(out / f"{stem}.md"), str(out / f"{stem}.json")]


def _cmd_eval(args: argparse.Namespace) -> int:
    from service.tools.evaluate import evaluate, markdown_table

    instrument = _instrument(args.instrument)
    try:
        solvers = build_solvers(args.solvers, instrument, args.model)
    except (ValueError, OSError) as err:
        raise CommandError(str(err)) from None
    if args.prefer is not None:
        from service.tools.prefer_eval import evaluate_prefer, prefer_table

        summary = evaluate_prefer(solvers, args.prefer, args.targets, args.seed, args.reference)
        print(prefer_table(summary), end="")
        if args.out is not None:
            print("wrote " + ", ".join(_write_report(args.out, f"eval_prefer_{args.prefer}", prefer_table(summary),
                                                     summary)))
        return 0
    if args.goal != "pose":
        from service.tools.goals_eval import evaluate_goal, goal_table

        summary = evaluate_goal(solvers, args.goal, args.targets, args.seed)
        print(goal_table(summary), end="")
        if args.out is not None:
            print("wrote " + ", ".join(_write_report(args.out, f"eval_{args.goal}", goal_table(summary), summary)))
        return 0
    summary = evaluate(solvers, args.targets, args.seed, args.out, progress=not args.no_progress)
    print(markdown_table(summary))
    if args.out is not None:
        print(f"wrote {args.out / 'eval.md'}, {args.out / 'eval.json'}, {args.out / 'eval_boxplot.png'}")
    return 0


def serve_config(args: argparse.Namespace) -> ServiceConfig:
    """The service's configuration: the defaults, then the ``--settings`` file, then the options given.

    ``--instrument`` chooses the instruments served (each keeps what the file says of it, its description
    replaced when ``NAME=DESCRIPTION``); ``--model NAME=MODEL`` gives one its model; ``--near-*`` and
    ``--home-q`` apply to each of them; ``--polish`` turns the polish on for those it names; ``--family-only``
    serves each only where a model's family covers it (no measurement).

    :raises SettingsError: on a setting the configuration refuses.
    """
    config = ServiceConfig.from_file(args.settings) if args.settings is not None else ServiceConfig()
    instruments = config.instruments
    if args.instrument:
        known = {i.name: i for i in instruments}
        chosen = []
        for text in args.instrument:
            given = InstrumentSettings.parse(text)
            base = known.get(given.name, given)
            chosen.append(_given(base, description=given.description))
        instruments = tuple(chosen)
    names = [i.name for i in instruments]
    models = dict(_named_model(text, names) for text in args.model)
    instruments = tuple(_given(i, model=models.get(i.name)) for i in instruments)
    goal_models: dict[str, tuple[Path, ...]] = {}
    for text in args.goal_model:
        name, path = _named_model(text, names, "--goal-model")
        goal_models[name] = (*goal_models.get(name, ()), path)
    instruments = tuple(_given(i, goal_models=goal_models.get(i.name)) for i in instruments)
    home_q = tuple(args.home_q) if args.home_q else None
    instruments = tuple(_given(i, near_position_mm=args.near_position_mm,
                               near_orientation_deg=args.near_orientation_deg, home_q=home_q) for i in instruments)
    for name in args.polish:
        if name != "all" and name not in names:
            raise SettingsError(f"--polish: no instrument {name!r} is served (serving {', '.join(names)})")
    instruments = tuple(replace(i, polish=True) if i.name in args.polish or "all" in args.polish else i
                        for i in instruments)
    if args.family_only:
        instruments = tuple(replace(i, family_only=True) for i in instruments)
    zenoh = _given(config.zenoh, mode=args.mode, listen=tuple(args.listen) if args.listen else None,
                   connect=tuple(args.connect) if args.connect else None, config_file=args.config, scout=args.scout,
                   insecure=True if args.insecure else None)
    recorder = _given(config.recorder, folder=args.recordings, flush_seconds=args.flush_seconds,
                      max_bytes=args.rotate_mb * MIB if args.rotate_mb is not None else None,
                      max_seconds=args.rotate_minutes * 60.0 if args.rotate_minutes is not None else None,
                      require_recording=args.require_recording,
                      keep_bytes=round(args.keep_mb * MIB) if args.keep_mb is not None else None,
                      keep_seconds=args.keep_days * 86400.0 if args.keep_days is not None else None)
    return _given(config, prefix=args.prefix, instruments=instruments, zenoh=zenoh, recorder=recorder,
                  summary_seconds=args.summary_seconds, viz=args.viz,
                  runtime_file=args.runtime_file)


def _named_model(text: str, names: Sequence[str], option: str = "--model") -> tuple[str, Path]:
    """``--model NAME=MODEL`` (or ``MODEL`` when one instrument is served) as ``(NAME, MODEL)``.

    :raises SettingsError: for a name that is not served.
    """
    name, sep, model = text.partition("=")
    if not sep:
        if len(names) != 1:
            raise SettingsError(f"{option} {text!r}: serving {', '.join(names)}: give NAME=MODEL")
        return names[0], Path(text)
    if name not in names:
        raise SettingsError(f"{option} {text!r}: no instrument {name!r} is served (serving {', '.join(names)})")
    return name, Path(model)


def _cmd_serve(args: argparse.Namespace) -> int:
    import logging

    from service.edge.app import serve

    try:
        config = serve_config(args)
    except SettingsError as err:
        raise CommandError(str(err)) from None
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return serve(config)
    except SettingsError as err:  # what only the instrument or Zenoh can judge, refused before anything starts
        raise CommandError(str(err)) from None


def _client_settings(args: argparse.Namespace, user: str = "console") -> ClientSettings:
    """The client's settings; without ``--config``, the local demo's ``user`` when a service made one on this host
    (:mod:`service.edge.site`)."""
    from service.edge.site import existing_local_site

    config = args.config
    connect = tuple(args.connect) if args.connect else (() if config is not None else None)
    if config is None and (site := existing_local_site()) is not None:
        config = site.client_config(user)
    return _given(ClientSettings(), connect=connect, config_file=config, prefix=args.prefix,
                  instrument=args.instrument, timeout_s=args.timeout)


def _cmd_client(args: argparse.Namespace) -> int:
    import json
    import time

    from service.edge.client import ServiceUnreachable, no_answer_hint, solve
    from service.edge.zenoh_config import init_log

    request: dict = {"id": args.id or f"cli-{time.time_ns()}"}
    if args.matrix is not None:
        if args.goal == "position":
            raise CommandError("--goal position: give --position X Y Z (a matrix holds an orientation)")
        request["matrix"] = [args.matrix[i:i + 4] for i in range(0, 16, 4)]
    elif args.position is not None:
        request["position"] = args.position
        if args.goal != "position":
            request["orientation"] = args.orientation or [0.0, 0.0, 1.0, 0.0]
        elif args.orientation is not None:
            raise CommandError("--goal position: a position goal has no orientation (leave --orientation out)")
    else:
        raise CommandError("give --position X Y Z [--orientation QX QY QZ QW] or --matrix (16 numbers, rows)")
    if args.goal == "position_priority":
        request["priority"] = "position"
    if args.seed is not None:
        request["seed"] = args.seed
    if args.allow_approximate:
        request["allow_approximate"] = True
    if args.deadline_us is not None:
        request["deadline_us"] = args.deadline_us
    if args.prefer is not None:
        request["prefer"] = args.prefer
    settings = _client_settings(args)
    init_log()
    try:
        result, commands = solve(settings, request, query=args.query)
    except ServiceUnreachable as err:
        raise CommandError(str(err)) from None
    for c in commands:
        print("joints", json.dumps(c, ensure_ascii=False))
    if result is None:
        print(f"endo-ik client: no result within {settings.timeout_s} s: {no_answer_hint(settings)}", file=sys.stderr)
        return 2
    print("result", _readable(result))
    return 0 if result["status"] in ("reached", "unreachable", "timed_out") else 1


def _readable(body: dict) -> str:
    """A result as indented JSON, one field a line, each list of numbers (q, q_start) on its own line."""
    import json

    lines = [f"  {json.dumps(k)}: {json.dumps(v, ensure_ascii=False)}" for k, v in body.items()]
    return "{\n" + ",\n".join(lines) + "\n}"


def _cmd_health(args: argparse.Namespace) -> int:
    from service.edge.client import health
    from service.edge.identity import Identity, default_runtime_file
    from service.edge.zenoh_config import init_log

    init_log()
    if not args.self_:
        ok, text = health(_client_settings(args, "monitor"))
        print(("healthy: " if ok else "unhealthy: ") + text)
        return 0 if ok else 1
    path = args.runtime_file or default_runtime_file()
    if path is None:
        raise CommandError("health --self: give --runtime-file FILE (or set ENDO_IK_RUNTIME_FILE)")
    try:
        me = Identity.read(path)
    except ValueError as err:
        print(f"unhealthy: {err}")
        return 1
    connect = tuple(args.connect) if args.connect else me.loopback_endpoints()
    config = _client_settings(args, "monitor").config_file
    for name in ([args.instrument] if args.instrument else me.instruments):
        settings = _given(ClientSettings(), connect=connect, prefix=me.prefix, instrument=name, timeout_s=args.timeout,
                          config_file=config)
        ok, text = health(settings, zid=me.zid)
        print(("healthy: " if ok else "unhealthy: ") + f"{name}: {text}")
        if not ok:
            return 1
    return 0


def _cmd_site_init(args: argparse.Namespace) -> int:
    from service.edge.access import load_access
    from service.edge.site import TLS_PORT, init_site

    try:
        access = load_access(args.access) if args.access is not None else None
        written = init_site(args.folder, args.host or ["localhost"], access, tuple(args.instrument) or
                            ("left", "right"), args.port or TLS_PORT)
    except (OSError, ValueError) as err:
        raise CommandError(str(err)) from None
    services = sorted({p.parent.name for p in written if p.name == "service.json5"})
    print(f"wrote {len(written)} files in {args.folder} (private: owner only). Serve each instrument with its own "
          f"identity: endo-ik serve --config {args.folder}/services/{services[0]}/service.json5 --instrument "
          f"{services[0].removeprefix('service-')}; give each user its folder of {args.folder}/clients/ "
          f"(endo-ik client --config {args.folder}/clients/USER/client.json5)")
    return 0


def _cmd_site_client(args: argparse.Namespace) -> int:
    from service.edge.site import LOCAL_USERS, existing_local_site

    site = existing_local_site()
    if site is None:
        raise CommandError("no local demo on this host yet: `endo-ik serve` makes it at its first start")
    if args.user not in LOCAL_USERS:
        raise CommandError(f"{args.user!r}: the local demo's users are {', '.join(LOCAL_USERS)}")
    print(site.client_config(args.user))
    return 0


def _cmd_router(args: argparse.Namespace) -> int:
    import logging

    from service.edge.router import route

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    listen = args.listen or ([] if args.config is not None else [DEFAULT_LISTEN])
    try:
        return route(listen, args.connect, args.config, args.scout, insecure=args.insecure)
    except SettingsError as err:
        raise CommandError(str(err)) from None


def _cmd_warm_up(args: argparse.Namespace) -> int:
    import time

    from service.edge.handler import RequestHandler
    from service.edge.wire import Workspace
    from service.solvers.acceptance import accept
    from service.solvers.polish import PolishConfig

    began = time.perf_counter()
    instrument = _instrument(args.instrument)
    try:
        solver = accept(instrument, args.model, polish=PolishConfig()).solver
    except (ValueError, OSError) as err:
        raise CommandError(str(err)) from None
    # what serve does before it says ready: one request of every kind, through the request handler
    outcomes = RequestHandler(solver, InstrumentSettings(name=DEFAULT_INSTRUMENT), Workspace.of(instrument)).warm_up()
    statuses: dict[str, list[str]] = {}
    for outcome in outcomes:
        assert outcome.result is not None
        body = outcome.result.body
        seen = statuses.setdefault(str(body["goal"]), [])
        if body["status"] not in seen:
            seen.append(str(body["status"]))
    order = ("reached", "unreachable", "timed_out", "failed", "rejected")

    def listed(seen: list[str]) -> str:
        names = [s.replace("_", " ") for s in sorted(seen, key=lambda s: order.index(s) if s in order else 9)]
        return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"

    solved = ", ".join(f"{goal} {listed(seen)}" for goal, seen in statuses.items())
    actor = "C API" if solver.fused is not None and solver.fused.native is not None else "Python binding"
    print(f"warm-up: {solver.model_id} on {instrument.description.name}: {solved}; kernels compiled or loaded from "
          f"their cache in {time.perf_counter() - began:.1f} s; the actor through onnxruntime's {actor}")
    return 0


def _cmd_model_info(args: argparse.Namespace) -> int:
    import json

    from service.core.family import StructureFamily
    from service.solvers.onnx_policy import UnreadableModel, model_info, shipped_models

    paths = [args.model] if args.model is not None else shipped_models()
    for path in paths:
        try:
            info = model_info(path)
        except (UnreadableModel, OSError) as err:
            raise CommandError(str(err)) from None
        if args.json:
            print(json.dumps({"model": str(path), "model_id": info.model_id, "sha256": info.sha256,
                              "goals": list(info.goals), "family": json.loads(info.family.to_json())}, indent=2))
            continue
        family = info.family
        if isinstance(family, StructureFamily):
            fewest, most = family.joint_counts
            print(f"{path}: {info.model_id}, solves {', '.join(info.goals)} goals, serves chains of {fewest} to {most} "
                  "joints of the three types, straight at rest, their numbers inside the ranges below, and the "
                  f"family around {family.nominal.name!r} (`--json` lists it)")
            for name, low, high, unit in family.rows():
                print(f"  {name:24s} {low:10.6g} … {high:.6g} {unit}")
            continue
        print(f"{path}: {info.model_id}, solves {', '.join(info.goals)} goals, serves the family around "
              f"{family.nominal.name!r}: "
              f"{len(family.structure)} joints ({', '.join(family.structure)}); spread: lengths "
              f"±{family.spread.lengths:.0%}, limits ±{family.spread.limits:.0%}, θ ±{family.spread.theta_rad:g} rad")
        for name, lo, hi, unit in family.rows():
            print(f"  {name:24s} {lo:10.6g}" + (f" {unit}" if lo == hi else f" … {hi:.6g} {unit}"))
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    import json

    from service.solvers.acceptance import VALIDATION_SEED, VALIDATION_TARGETS, NoModelServes, accept, measure

    targets = VALIDATION_TARGETS if args.targets is None else args.targets
    seed = VALIDATION_SEED if args.seed is None else args.seed
    if targets < 1:
        raise CommandError(f"--targets: expected at least 1, got {targets}")
    instrument = _instrument(args.description)
    try:
        accepted = accept(instrument, args.model, strict=args.family_only, targets=targets, seed=seed,
                          restarts=args.restarts)
    except NoModelServes as err:
        if args.json:
            print(json.dumps({"description": instrument.description.name, "sha256": instrument.description.sha256,
                              "served": False, "candidates": [_candidate_json(c) for c in err.candidates]}, indent=2))
            return 1
        raise CommandError(str(err), code=1) from None
    except (ValueError, OSError) as err:
        raise CommandError(str(err)) from None
    # a family's member, measured all the same
    extra = measure(accepted.solver, targets, seed) if args.measure and accepted.measurement is None else None
    if args.json:
        print(json.dumps({"description": instrument.description.name, "sha256": instrument.description.sha256,
                          "served": True, "model": accepted.solver.model_id, **accepted.to_dict(),
                          **({"measured": extra.to_dict()} if extra is not None else {}),
                          "candidates": [_candidate_json(c) for c in accepted.candidates]}, indent=2))
        return 0
    how = "by its family" if accepted.by == "family" else "by measurement"
    print(f"{instrument.description.name} (sha256 {instrument.description.sha256[:12]}…): served by "
          f"{accepted.solver.model_id} ({how})")
    for candidate in accepted.candidates:
        print(f"  - {candidate.text()}")
    if extra is not None:
        print(f"  measured (--measure): {extra.figure()}" + (f"; worst: {extra.worst_text()}" if extra.worst else ""))
    return 0


def _candidate_json(candidate: Any) -> dict[str, Any]:
    return {"model": str(candidate.path), "family": candidate.family or "covers it",
            "measurement": candidate.measurement.to_dict() if candidate.measurement is not None else None,
            "not_measured": candidate.why_not_measured}


def _cmd_bench(args: argparse.Namespace) -> int:
    import json

    from service.tools.bench import bench_service, service_table, write

    if args.what in ("solvers", "all"):
        from service.tools.bench import bench_solvers, solvers_plot, solvers_table

        try:
            solver_results = bench_solvers(n=args.targets, seed=args.seed, passes=args.passes,
                                           instrument=_instrument(args.instrument), model=args.model)
        except (ValueError, OSError) as err:  # a model that cannot serve the instrument
            raise CommandError(str(err)) from None
        table = solvers_table(solver_results)
        print(table)
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "bench_solvers.json").write_text(json.dumps(solver_results, indent=2) + "\n")
            (args.out / "bench_solvers.md").write_text(table)
            solvers_plot(solver_results, args.out / "bench_solvers.png")
        if args.prefer:
            from service.tools.bench import bench_prefer
            from service.tools.prefer_eval import prefer_table

            for summary in bench_prefer(_instrument(args.instrument), args.model, args.prefer, args.prefer_targets,
                                        args.seed):
                print(prefer_table(summary))
                if args.out is not None:
                    _write_report(args.out, f"bench_prefer_{summary['prefer']}", prefer_table(summary), summary)
    if args.what in ("service", "all"):
        from service.edge.zenoh_config import init_log

        init_log()
        connect = args.connect[0] if args.connect else None
        serve_args: tuple[str, ...] = ()
        if args.instrument is not None:
            serve_args += ("--instrument", f"{DEFAULT_INSTRUMENT}={args.instrument}")
        if args.model is not None:
            serve_args += ("--model", f"{DEFAULT_INSTRUMENT}={args.model}")
        if args.rate is not None:
            from service.tools.bench import bench_stream, stream_table

            results = bench_stream(rate_hz=args.rate, seconds=args.seconds, connect=connect, seed=args.seed,
                                   serve_args=serve_args, instrument=_instrument(args.instrument),
                                   recordings=args.recordings)
            write(results, stream_table(results), args.out, "bench_stream")
        else:
            results = bench_service(n=args.n, connect=connect, seed=args.seed, serve_args=serve_args,
                                    instrument=_instrument(args.instrument))
            write(results, service_table(results), args.out)
    return 0


def _recordings(given: Sequence[Path]) -> list[Path]:
    """The files to replay: each file given, and each folder's ``*.mcap`` files except empty ones (nothing was
    ever written in them), each skipped with a note on stderr.

    :raises CommandError: for a path that does not exist, or when no recording is found.
    """
    paths = []
    for p in given:
        if p.is_dir():
            for f in sorted(p.glob("*.mcap")):
                if f.is_file() and f.stat().st_size == 0:
                    print(f"endo-ik replay: skipped {f}: empty (0 bytes: nothing was recorded in it)", file=sys.stderr)
                else:
                    paths.append(f)
        elif p.exists():
            paths.append(p)
        else:
            raise CommandError(f"cannot read {p}: no such file or folder")
    if not paths:
        raise CommandError(f"no recordings (*.mcap) in {', '.join(str(p) for p in given)}")
    return paths


def _cmd_replay(args: argparse.Namespace) -> int:
    from service.tools.replay import ReplayTolerance, UnreadableRecording, replay, write_json

    paths = _recordings(args.recordings)
    if args.export_foxglove is not None:
        from service.tools.foxglove_export import export_foxglove

        if len(paths) != 1:
            raise CommandError("--export-foxglove: give exactly one recording")
        try:
            added = export_foxglove(paths[0], args.export_foxglove)
        except UnreadableRecording as err:
            raise CommandError(f"cannot read {err}") from None
        except OSError as err:
            raise CommandError(f"cannot write {args.export_foxglove}: {err}") from None
        print(f"wrote {args.export_foxglove}: the recording and {added} viewer messages (open it in Foxglove)")
        return 0
    from service.tools.replay import ReplaySolvers

    models: dict[str | None, Path] = {}
    for text in args.model:
        name, sep, model = text.partition("=")
        models[name if sep else None] = Path(model if sep else text)
    solvers = ReplaySolvers(_instrument(args.instrument) if args.instrument else None, models,
                            args.goal_model or None)
    tol = ReplayTolerance(q=args.tol_q, position_mm=args.tol_position_mm, orientation_deg=args.tol_orientation_deg,
                          steps=args.tol_steps)
    try:
        report = replay(paths, solvers, tol, check=args.check, progress=not args.no_progress)
    except UnreadableRecording as err:
        raise CommandError(f"cannot read {err}") from None
    except (ValueError, OSError) as err:  # a model that cannot serve a recorded description
        raise CommandError(str(err)) from None
    print(report.text(), end="")
    if args.json is not None:
        write_json(report, args.json)
    return 1 if report.regression else 0


DESCRIPTION_HELP = "instrument description: a JSON file or a shipped one's name (default: Table I)"
MODEL_HELP = "ONNX policy (default: the shipped model whose family covers the instrument)"


def _one_instrument_options(p: argparse.ArgumentParser, model_help: str = MODEL_HELP) -> None:
    """``--instrument DESCRIPTION`` and ``--model MODEL``: the options of a command that solves for one instrument in
    this process (``warm-up``, ``bench``, ``eval``); ``serve`` and ``replay`` name an instrument by its id."""
    p.add_argument("--instrument", default=None, metavar="DESCRIPTION", help=DESCRIPTION_HELP)
    p.add_argument("--model", type=Path, default=None, help=model_help)


def _log_level_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="endo-ik",
        description="Inverse kinematics of endoscopic instruments from their description (first the 5-DOF "
                    "i²Snake) with a learned PPO policy, served over Zenoh and recorded to MCAP. Units: mm and rad.")
    sub = parser.add_subparsers(dest="command", required=True)

    d = ServiceConfig()  # the defaults, which the help texts say
    instrument = d.instruments[0]
    sv = sub.add_parser("serve", help=f"serve IK over Zenoh (default: a {d.zenoh.mode} on {DEFAULT_LISTEN}, "
                                      "the shipped model)")
    sv.add_argument("--settings", type=Path, default=None, metavar="FILE.json",
                    help="the service's settings, a JSON file (the README's format; relative paths are relative to "
                         "it); the options below apply on top")
    sv.add_argument("--instrument", action="append", metavar="NAME[=DESCRIPTION]",
                    help="serve an instrument under the id NAME (the keys' chunk), with its description: a JSON file "
                         f"or a shipped one's name ({', '.join(shipped_descriptions())}; default the first); "
                         f"repeat for several (default: {', '.join(i.name for i in d.instruments)}, or the settings "
                         "file's)")
    sv.add_argument("--model", action="append", default=[], metavar="NAME=MODEL",
                    help="the ONNX policy of instrument NAME (default: the shipped model whose family covers its "
                         "description); repeatable")
    sv.add_argument("--goal-model", action="append", default=[], metavar="NAME=MODEL",
                    help="an ONNX policy for the goals below a pose (position, position priority) of instrument NAME "
                         "(default: the shipped one whose family covers its description); repeatable")
    sv.add_argument("--prefix", default=None, help=f"key prefix (default {d.prefix})")
    sv.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"Zenoh listen endpoint (repeatable; default {DEFAULT_LISTEN}, or with --config the file's)")
    sv.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    sv.add_argument("--mode", default=None, choices=MODES,
                    help=f"Zenoh mode (default {d.zenoh.mode})")
    sv.add_argument("--config", type=Path, default=None,
                    help=f"Zenoh JSON5 config file, applied first (default: ${ZENOH_CONFIG_ENV})")
    sv.add_argument("--insecure", action="store_true", default=None,
                    help="no access control and no authentication: anyone who reaches the service may command the "
                         "instrument (a lab bench; said at every start). Default: the local demo's users on this "
                         "host, or --config's")
    sv.add_argument("--scout", action=argparse.BooleanOptionalAction, default=None,
                    help=f"allow multicast scouting (default {'on' if d.zenoh.scout else 'off'})")
    sv.add_argument("--recordings", type=Path, default=None,
                    help=f"MCAP folder (default ${RECORDINGS_ENV} or {DEFAULT_RECORDINGS}/)")
    sv.add_argument("--flush-seconds", type=float, default=None,
                    help=f"recording flush period (default {d.recorder.flush_seconds:g} s)")
    sv.add_argument("--rotate-mb", type=int, default=None,
                    help=f"start a new recording past this size (default {d.recorder.max_bytes // MIB} MiB)")
    sv.add_argument("--rotate-minutes", type=float, default=None,
                    help=f"start a new recording past this age (default {d.recorder.max_seconds / 60:g} minutes)")
    sv.add_argument("--require-recording", action=argparse.BooleanOptionalAction, default=None,
                    help="fail closed: while recording fails, reject targets and solves (default "
                         f"{'on' if d.recorder.require_recording else 'off'}: serve, and report the failure)")
    sv.add_argument("--keep-mb", type=float, default=None, metavar="MB",
                    help="bound the recordings folder to this many MiB, oldest files removed first, never the open "
                         "one (at least two rotations; default: no bound)")
    sv.add_argument("--keep-days", type=float, default=None, metavar="DAYS",
                    help="remove recordings older than this (default: kept)")
    sv.add_argument("--runtime-file", type=Path, default=None, metavar="FILE",
                    help="write who this service is here once ready, for `endo-ik health --self` "
                         "(default $ENDO_IK_RUNTIME_FILE, else none)")
    sv.add_argument("--summary-seconds", type=float, default=None,
                    help=f"log a summary per instrument this often (default {d.summary_seconds:g} s)")
    sv.add_argument("--family-only", action="store_true",
                    help="serve an instrument only where a model's family covers it (a strict site); without it, one "
                         "outside every family is measured at start and served if every target is reached")
    sv.add_argument("--polish", action="append", default=[], metavar="INSTRUMENT",
                    help="polish this instrument's reached solves to ~1e-6 mm too (best efforts are always polished "
                         "to the bounded optimum; repeatable; 'all' for every one)")
    sv.add_argument("--near-position-mm", type=float, default=None, metavar="MM",
                    help="every instrument: a target this close to the current tip (and --near-orientation-deg) "
                         f"is commanded as its final q only (default {instrument.near_position_mm:g})")
    sv.add_argument("--near-orientation-deg", type=float, default=None, metavar="DEG",
                    help=f"every instrument: see --near-position-mm (default {instrument.near_orientation_deg:g})")
    sv.add_argument("--home-q", type=float, nargs="+", default=None, metavar="Q",
                    help="every instrument: the configuration assumed commanded before the first request, one value "
                         "per joint, mm then rad (default: every joint at 0, held inside its limits)")
    sv.add_argument("--viz", default=None, choices=VIZ_MODES,
                    help="Foxglove channels: the final configuration of each request, every path step, "
                         f"or none (default: {d.viz}; they cost solve time; see README)")
    _log_level_option(sv)
    sv.set_defaults(func=_cmd_serve)

    ro = sub.add_parser("router", help="a Zenoh router for a fleet (services and clients connect to it; no zenohd "
                                       "needed), with the access control of --config")
    ro.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"listen endpoint (repeatable; default {DEFAULT_LISTEN}, or the --config file's)")
    ro.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another router to join (repeatable)")
    ro.add_argument("--config", type=Path, default=None,
                    help="Zenoh JSON5 config file, applied first: config/zenoh-secure.json5 for the roles' rules")
    ro.add_argument("--scout", action="store_true", help="allow multicast scouting (default off)")
    ro.add_argument("--insecure", action="store_true",
                    help="route beyond this host without access control or encryption (a lab bench; said loudly)")
    _log_level_option(ro)
    ro.set_defaults(func=_cmd_router)

    si = sub.add_parser("site", help="the files a deployment needs to run with access control: a site with mutual "
                                     "TLS (init), or the local demo's client configurations")
    site_sub = si.add_subparsers(dest="site_command", required=True)
    init = site_sub.add_parser("init", help="a new site in FOLDER: a CA, per user a certificate, a key and a Zenoh "
                                            "configuration; the service's and the router's (private files)")
    init.add_argument("folder", type=Path)
    init.add_argument("--host", action="append", default=[], metavar="HOST",
                      help="a name or address the service and the router are reached at (repeatable; the first is "
                           "the clients' endpoint; localhost and 127.0.0.1 are added)")
    init.add_argument("--instrument", action="append", default=[], metavar="ID",
                      help="an instrument of the site (repeatable; default left and right): a service, a console and "
                           "a robot each, and one monitor of all")
    init.add_argument("--access", type=Path, default=None, metavar="FILE",
                      help="the users instead: an access table such as config/access.json")
    init.add_argument("--port", type=int, default=None, help="the TLS port (default: the port of the default listen "
                                                              f"endpoint, {DEFAULT_LISTEN.rsplit(':', 1)[1]})")
    init.set_defaults(func=_cmd_site_init)
    local = site_sub.add_parser("client", help="print the path of a user's Zenoh client configuration of the local "
                                               "demo (made by the first `endo-ik serve` on this host)")
    local.add_argument("user", nargs="?", default="console", help="console (default), robot, monitor")
    local.set_defaults(func=_cmd_site_client)

    client = ClientSettings()

    def zenoh_client_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"the service's endpoint (repeatable; default {', '.join(client.connect)})")
        p.add_argument("--prefix", default=None, help=f"key prefix (default {client.prefix})")
        p.add_argument("--instrument", default=None, help=f"instrument id (default {client.instrument})")
        p.add_argument("--timeout", type=float, default=None, help=f"seconds to wait (default {client.timeout_s:g})")
        p.add_argument("--config", type=Path, default=None, metavar="FILE",
                       help="a Zenoh JSON5 file applied first: credentials or TLS for a secured service "
                            "(its connect endpoints are used unless --connect is given)")

    cl = sub.add_parser("client", help="publish (or --query) one target, print its joint commands and result")
    cl.add_argument("--position", type=float, nargs=3, metavar=("X", "Y", "Z"), help="target position, mm")
    cl.add_argument("--orientation", type=float, nargs=4, metavar=("QX", "QY", "QZ", "QW"),
                    help="unit quaternion, scalar last (default 0 0 1 0: the straight instrument's tip)")
    cl.add_argument("--matrix", type=float, nargs=16, help="4x4 pose, rows, mm")
    cl.add_argument("--seed", type=float, nargs="+", metavar="Q",
                    help="start configuration, one value per joint: mm, then rad")
    cl.add_argument("--goal", default="pose", choices=GOALS,
                    help="pose (default); position: the position alone (no orientation sent); position_priority: "
                         "the position first, then the orientation (priority: position)")
    cl.add_argument("--id", default=None)
    cl.add_argument("--allow-approximate", action="store_true",
                    help="command an unreachable (or timed-out) target's best effort")
    cl.add_argument("--deadline-us", type=float, default=None, metavar="US",
                    help="the solve's time budget, µs: cut short, it answers timed_out with its best so far")
    cl.add_argument("--prefer", default=None, choices=PREFERENCES,
                    help="which solution where the goal leaves freedom: nearest (least motion from the start), smooth "
                         "(least bending) or any (default: the instrument's setting)")
    cl.add_argument("--query", action="store_true", help="use the solve queryable instead of a put on target")
    zenoh_client_options(cl)
    cl.set_defaults(func=_cmd_client)

    he = sub.add_parser("health", help="exit 0 when the service is alive and answering")
    zenoh_client_options(he)
    he.add_argument("--self", dest="self_", action="store_true",
                    help="ask the service that wrote --runtime-file (the container's own: its endpoints, and an "
                         "answer from its Zenoh session only)")
    he.add_argument("--runtime-file", type=Path, default=None, metavar="FILE",
                    help="what serve wrote (default $ENDO_IK_RUNTIME_FILE)")
    he.set_defaults(func=_cmd_health)

    wu = sub.add_parser("warm-up", help="compile the solver's kernels into their cache (the image does at build)")
    _one_instrument_options(wu)
    wu.set_defaults(func=_cmd_warm_up)

    mi = sub.add_parser("model-info", help="what a model serves: its instrument family (structure, every range)")
    mi.add_argument("model", type=Path, nargs="?", default=None, help="ONNX policy (default: every shipped one)")
    mi.add_argument("--json", action="store_true", help="print JSON")
    mi.set_defaults(func=_cmd_model_info)

    va = sub.add_parser("validate", help="which model serves a description, and how: its family, or a measurement "
                                         "of it (what serve does at start)")
    va.add_argument("description", metavar="DESCRIPTION", help=DESCRIPTION_HELP)
    va.add_argument("--model", type=Path, default=None, help="the model to judge (default: every shipped one)")
    va.add_argument("--targets", type=int, default=None, metavar="N",
                    help="reachable targets the measurement solves (default 3000)")
    va.add_argument("--seed", type=int, default=None, help="the measurement's draw (default 0: what serve measures)")
    va.add_argument("--family-only", action="store_true", help="a family alone serves (a strict site's setting)")
    va.add_argument("--restarts", type=int, default=None, metavar="N",
                    help="a best effort's restarts in place of the model's (the instrument setting restarts)")
    va.add_argument("--measure", action="store_true",
                    help="measure the model that serves it even where its family covers it (the figure beside)")
    va.add_argument("--json", action="store_true", help="print JSON")
    va.set_defaults(func=_cmd_validate)

    be = sub.add_parser("bench", help="benchmarks that print tables: solvers side by side, latency over Zenoh")
    be.add_argument("what", choices=("solvers", "service", "all"),
                    help="solvers: every solver on the protocol's targets; service: latency over Zenoh; all: both")
    be.add_argument("--n", type=int, default=300, help="service: requests per case (default 300)")
    be.add_argument("--rate", type=float, default=None, metavar="HZ",
                    help="service: stream targets at this rate (a haptic master's: 1000) beside a bare Zenoh echo, "
                         "instead of one request at a time")
    be.add_argument("--seconds", type=float, default=60.0, help="service --rate: the stream's length (default 60)")
    be.add_argument("--recordings", type=Path, default=None, metavar="DIR",
                    help="service --rate: keep the service's recording here (to replay and --check it)")
    be.add_argument("--targets", type=int, default=2000, help="solvers: protocol targets (default 2000)")
    be.add_argument("--passes", type=int, default=3,
                    help="solvers: passes over the targets; a target's time is the fastest of its passes (default 3)")
    be.add_argument("--prefer", action="append", default=[], choices=[p for p in PREFERENCES if p != "any"],
                    help="solvers: also each preference's time and its answers against the optimum, policy and gn "
                         "(repeatable; on a redundant --instrument: a pose on Table I leaves no freedom)")
    be.add_argument("--prefer-targets", type=int, default=200, help="solvers --prefer: poses (default 200)")
    be.add_argument("--seed", type=int, default=1)
    be.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="a running service (default: start one on a free loopback port)")
    _one_instrument_options(be)
    be.add_argument("--out", type=Path, default=None, help="folder for bench_service.md and .json")
    be.set_defaults(func=_cmd_bench)

    rp = sub.add_parser("replay", help="re-solve recorded requests with today's model (or --check the recording)")
    rp.add_argument("recordings", type=Path, nargs="+", help="MCAP files or folders of them")
    rp.add_argument("--model", action="append", default=[], metavar="[NAME=]MODEL",
                    help="ONNX policy for every instrument, or NAME=MODEL for one (repeatable; default: the shipped "
                         "model whose family covers each instrument's description)")
    rp.add_argument("--goal-model", action="append", default=[], type=Path, metavar="MODEL",
                    help="ONNX policy for the goals below a pose (repeatable; default: the shipped ones whose family "
                         "covers each instrument's description)")
    rp.add_argument("--instrument", default=None, metavar="DESCRIPTION",
                    help="solve and check with this description (a file or a shipped one's name) instead of the "
                         "recorded one")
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
    ev.add_argument("--solvers", default="dls",
                    help=f"comma-separated solver names: {', '.join(SOLVER_NAMES)} (default: dls)")
    ev.add_argument("--targets", type=int, default=10_000, help="number of targets, half reachable (default 10000)")
    ev.add_argument("--seed", type=int, default=1, help="seed of targets and start configurations (default 1)")
    ev.add_argument("--out", type=Path, default=None, help="folder for eval.md, eval.json, eval_boxplot.png")
    _one_instrument_options(ev, model_help=f"{MODEL_HELP}, for solver 'policy'")
    ev.add_argument("--goal", default="pose", choices=GOALS,
                    help="pose: the paper's protocol (default); position: random reachable positions, the joint "
                         "motion against the minimal-displacement optimum; position_priority: master poses 1-10° "
                         "off the instrument's set, the orientation against the bounded optimum at the position")
    ev.add_argument("--prefer", default=None, choices=[p for p in PREFERENCES if p != "any"],
                    help="which solution: reachable poses from starts near them, each solver with the preference and "
                         "without, against the preference's optimum (SLSQP) on the first --reference targets")
    ev.add_argument("--reference", type=int, default=100, help="--prefer: targets against the optimum (default 100)")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    ev.set_defaults(func=_cmd_eval)

    _contributed_commands(sub)
    return parser


def _contributed_commands(sub: argparse._SubParsersAction) -> None:
    """The subcommands other installed packages contribute (entry point group :data:`COMMANDS_GROUP`)."""
    seen = set()
    for ep in sorted(entry_points(group=COMMANDS_GROUP), key=lambda e: e.name):
        if ep.value in seen:
            continue
        seen.add(ep.value)
        try:
            add = ep.load()
        except Exception as err:  # a broken contribution must not take the other commands down
            print(f"endo-ik: the {ep.name} commands ({ep.value}) are unavailable: {err}", file=sys.stderr)
            continue
        add(sub)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CommandError as err:
        print(f"endo-ik {args.command}: {err}", file=sys.stderr)
        return err.code


if __name__ == "__main__":
    sys.exit(main())
