"""``endo-ik serve``: the service process. Configuration in, one Zenoh session, one node per instrument.

The configuration is one :class:`~service.edge.config.ServiceConfig` (defaults, ``--settings`` file,
command line). Zenoh configuration, in order: Zenoh's defaults; the file of ``--config`` (or
``ZENOH_CONFIG``); then the service's settings (mode, listen, connect, multicast scouting off unless
``--scout``). Without any option the service is a peer listening on
:data:`~service.edge.config.DEFAULT_LISTEN`, announcing itself nowhere.
"""

from __future__ import annotations

import gc
import json
import logging
import os
import signal
import threading
import time
from dataclasses import replace
from importlib.metadata import PackageNotFoundError, version

import zenoh

from service.core.description import resolve_description
from service.core.kinematics import Instrument
from service.edge.config import DEFAULT_LISTEN, InstrumentSettings, ServiceConfig, SettingsError
from service.edge.exposure import config_json, judge
from service.edge.foxglove import LiveViz
from service.edge.handler import RequestHandler
from service.edge.identity import Identity
from service.edge.memory import TRIM_SECONDS, trim
from service.edge.node import InstrumentNode, _Sequence
from service.edge.recorder import Recorder
from service.edge.site import HOME_ENV, local_site
from service.edge.wire import Workspace
from service.edge.zenoh_config import endpoints, error_text, init_log
from service.solvers.acceptance import Acceptance, accept
from service.solvers.policy import PolicySolver
from service.solvers.polish import BEST_EFFORTS, PolishConfig

log = logging.getLogger("endo_ik.serve")


def service_version() -> str:
    try:
        return version("endo-ik")
    except PackageNotFoundError:
        return "0+unknown"


def _metadata(config: ServiceConfig, solvers: dict[str, PolicySolver],
              accepted: dict[str, Acceptance]) -> dict[str, str]:
    first = next(iter(solvers.values()))
    meta = {
        "service_version": service_version(),
        "instrument_description": first.instrument.description.canonical_json(),  # the first one's, as before
        "instrument_sha256": first.instrument.description.sha256,
        "configuration": json.dumps(config.to_dict(), sort_keys=True),  # a settings file (endo-ik serve --settings)
    }
    for name, solver in solvers.items():
        meta[f"instrument_description.{name}"] = solver.instrument.description.canonical_json()
        meta[f"model.{name}"] = solver.model_id
        meta[f"acceptance.{name}"] = json.dumps(accepted[name].to_dict(), sort_keys=True)  # family, or the figure
        meta[f"formulation.{name}"] = solver.formulation.to_json()
        sha = getattr(solver.policy, "info", None)
        if sha is not None:
            meta[f"model_sha256.{name}"] = sha.sha256
        for goal, other in solver.goal_models.items():  # the models of the goals below a pose, each named
            meta[f"model.{name}.{goal}"] = other.model_id
            meta[f"formulation.{name}.{goal}"] = other.formulation.to_json()
    return meta


def load_instrument(settings: InstrumentSettings) -> tuple[Instrument, InstrumentSettings]:
    """One served instrument's kinematics from its description, and its settings resolved against it
    (:meth:`~service.edge.config.InstrumentSettings.resolved`: ``home_q``, ``max_joint_speed``).

    :raises SettingsError: naming the instrument, for a description that cannot be read or is not valid, or a
        ``home_q`` / ``max_joint_speed`` that does not fit it.
    """
    try:
        instrument = Instrument.from_file(resolve_description(settings.description))
    except (OSError, ValueError) as err:
        raise SettingsError(f"instrument {settings.name!r}: {err}") from None
    return instrument, settings.resolved(instrument)


def load_solver(settings: InstrumentSettings, instrument: Instrument) -> Acceptance:
    """The policy of one served instrument and how it was accepted: the first model whose family covers the
    description, else (unless ``family_only``) the first the measurement accepts (:func:`accept`).

    :raises SettingsError: for a model that cannot be served (no such file, not ONNX, made for another
        formulation, no model's family covers it and none measured well), naming the instrument and every model's
        reason.
    """
    try:
        accepted = accept(instrument, settings.model, strict=settings.family_only,
                          polish=PolishConfig() if settings.polish else BEST_EFFORTS, goal_models=settings.goal_models,
                          restarts=settings.restarts)
    except (ValueError, OSError) as err:  # ModelMismatchError and UnreadableModel are ValueErrors
        raise SettingsError(f"instrument {settings.name!r}: {err}") from None
    if accepted.measurement is not None:
        log.info("%s: %s, outside every family, served by measurement: %s", settings.name,
                 accepted.solver.model_id, accepted.measurement.figure())
    return accepted


def serve(config: ServiceConfig, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set (or SIGINT/SIGTERM in the main thread); returns the exit code.

    :raises SettingsError: before anything starts, for a description or settings it refuses (:func:`load_instrument`)
        or a Zenoh configuration Zenoh refuses (its file missing or malformed, say), a model that cannot be served
        (:func:`load_solver`), a Zenoh session that cannot open (a port in use), or a recordings folder that cannot
        be written; none of them leaves a file behind.
    """
    stop = stop or threading.Event()
    loaded = {i.name: load_instrument(i) for i in config.instruments}
    config = replace(config, instruments=tuple(settings for _, settings in loaded.values()))
    init_log()
    zenoh_settings = config.zenoh
    if zenoh_settings.config_file is None and not zenoh_settings.insecure:  # the embedded default: the local demo
        try:
            demo = local_site()
        except OSError as err:
            raise SettingsError(f"the local demo's folder (${HOME_ENV}, default ~/.config/endo-ik): {err}; set "
                                f"{HOME_ENV} to a folder of yours, or give --config") from None
        zenoh_settings = replace(zenoh_settings, config_file=demo.service_config,
                                 listen=zenoh_settings.listen or (DEFAULT_LISTEN,))
    if zenoh_settings.config_file is not None and not zenoh_settings.config_file.exists():
        raise SettingsError(f"zenoh config file {zenoh_settings.config_file}: no such file (a site's service "
                            "configuration: endo-ik site init FOLDER, then --config FOLDER/services/SERVICE/"
                            "service.json5; in the image, mount FOLDER/services/SERVICE at /etc/endo-ik)")
    try:
        zenoh_config = zenoh_settings.build()
    except zenoh.ZError as err:  # the file is named when the user gave one (the local demo's is ours)
        where = f"zenoh config file {config.zenoh.config_file}" if config.zenoh.config_file else "zenoh settings"
        raise SettingsError(f"{where}: {error_text(err)}") from None
    listen, connect = endpoints(zenoh_config, "listen"), endpoints(zenoh_config, "connect")
    exposure = judge(config_json(zenoh_config), listen, [i.name for i in config.instruments], config.prefix)
    if zenoh_settings.insecure:
        log.warning("INSECURE (--insecure): %s; for a lab bench only",
                    "; ".join(exposure.refusals + exposure.warnings) or "as asked")
    elif exposure.refusals:
        hint = ("serve a site's configuration (endo-ik site init FOLDER; then --config "
                "FOLDER/services/<service>/service.json5), or --insecure for a lab bench")
        raise SettingsError(f"zenoh: refusing to listen on {', '.join(listen)}: {'; '.join(exposure.refusals)}; "
                            f"{hint}")
    for warning in exposure.warnings if not zenoh_settings.insecure else ():
        log.warning("%s (this host only: served)", warning)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    accepted = {name: load_solver(settings, instrument) for name, (instrument, settings) in loaded.items()}
    solvers = {name: a.solver for name, a in accepted.items()}
    warm_s = time.perf_counter()
    for name, solver in solvers.items():  # compile (or load the compiled) kernels before anyone waits on them:
        instrument, settings = loaded[name]  # one request of each kind, every goal, through the handler as served
        RequestHandler(solver, settings, Workspace.of(instrument)).warm_up()
    warm_s = time.perf_counter() - warm_s
    # What start-up made (models, kernels, descriptions) lives as long as the service: out of the collector's
    # reach, so that a collection in the stream walks only what requests make (docs/performance.md)
    gc.collect()
    gc.freeze()
    try:  # before the recorder: a start that fails here (a port in use) leaves no file behind
        session = zenoh.open(zenoh_config)
    except zenoh.ZError as err:
        where = ", ".join([*(f"listen {e}" for e in listen), *(f"connect {e}" for e in connect)]) or "no endpoint"
        raise SettingsError(f"zenoh: cannot open the session ({where}): {error_text(err, connect)}") from None
    try:
        recorder = Recorder(config.recorder, _metadata(config, solvers, accepted)).start()
    except OSError as err:
        session.close()
        raise SettingsError(f"recordings {config.recorder.folder}: {err}") from None
    except BaseException:
        session.close()
        raise
    nodes: list[InstrumentNode] = []
    instruments = {name: s.instrument for name, s in solvers.items()}
    viz = LiveViz(recorder, instruments, every_step=config.viz == "steps").start() if config.viz != "off" else None
    try:
        sequence = _Sequence()
        for settings in config.instruments:
            nodes.append(InstrumentNode(settings, solvers[settings.name], session, config.prefix,
                                        recorder, sequence, viz, accepted[settings.name].to_dict()).start())
        if config.runtime_file is not None:  # who answers health --self: this session, on these endpoints
            Identity(str(session.zid()), os.getpid(), config.prefix, tuple(i.name for i in config.instruments),
                     listen).write(config.runtime_file)
        log.info("endo-ik %s ready: zenoh %s, listen %s, connect %s, prefix %s, recordings %s (every goal's "
                 "kernels compiled or loaded in %.1f s)", service_version(), config.zenoh.mode,
                 ", ".join(listen) or "nowhere", ", ".join(connect) or "none", config.prefix, config.recorder.folder,
                 warm_s)
        last = last_trim = time.monotonic()
        while not stop.wait(0.2):
            for node in nodes:  # the …/recording token follows the recorder's state
                node.watch_recording()
            if time.monotonic() - last_trim >= TRIM_SECONDS:  # RSS follows use (service/edge/memory.py)
                last_trim = time.monotonic()
                trim()
            if time.monotonic() - last >= config.summary_seconds:
                last = time.monotonic()
                for node in nodes:
                    w = node.take_window()
                    if w.requests or w.dropped:
                        d = w.as_dict()
                        log.info("%s: %d requests in %.0f s (reached %d, unreachable %d, timed out %d, failed %d, "
                                 "rejected %d), "
                                 "%d dropped, solve p50 %.0f µs p99 %.0f µs", node.name, w.requests,
                                 config.summary_seconds, w.reached, w.unreachable, w.timed_out, w.failed, w.rejected,
                                 w.dropped,
                                 d["solve_us_p50"], d["solve_us_p99"])
        log.info("stopping")
    finally:
        if config.runtime_file is not None:
            config.runtime_file.unlink(missing_ok=True)
        for node in nodes:
            node.close()
        if viz is not None:
            viz.close()
        recorder.close()
        session.close()
        log.info("stopped; recordings: %s", ", ".join(str(p) for p in recorder.files))
    return 0
