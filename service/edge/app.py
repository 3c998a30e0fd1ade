"""``endo-ik serve``: the service process. Configuration in, one Zenoh session, one node per instrument.

The configuration is one :class:`~service.edge.config.ServiceConfig` (defaults, ``--settings`` file,
command line). Zenoh configuration, in order: Zenoh's defaults; the file of ``--config`` (or
``ZENOH_CONFIG``); then the service's settings (mode, listen, connect, multicast scouting off unless
``--scout``). Without any option the service is a peer listening on
:data:`~service.edge.config.DEFAULT_LISTEN`, announcing itself nowhere.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from importlib.metadata import PackageNotFoundError, version

import numpy as np
import zenoh

from service.core.kinematics import Instrument
from service.edge.config import ServiceConfig, SettingsError
from service.edge.foxglove import LiveViz
from service.edge.node import InstrumentNode, _Sequence
from service.edge.recorder import Recorder
from service.edge.zenoh_config import init_log
from service.solvers.policy import PolicySolver
from service.solvers.polish import PolishConfig

log = logging.getLogger("endo_ik.serve")


def service_version() -> str:
    try:
        return version("endo-ik")
    except PackageNotFoundError:
        return "0+unknown"


def _metadata(config: ServiceConfig, solvers: dict[str, PolicySolver]) -> dict[str, str]:
    first = next(iter(solvers.values()))
    meta = {
        "service_version": service_version(),
        "instrument_description": first.instrument.description.canonical_json(),
        "instrument_sha256": first.instrument.description.sha256,
        "configuration": json.dumps(config.to_dict(), sort_keys=True),  # a settings file (endo-ik serve --settings)
    }
    for name, solver in solvers.items():
        meta[f"model.{name}"] = solver.model_id
        meta[f"formulation.{name}"] = solver.formulation.to_json()
        sha = getattr(solver.policy, "info", None)
        if sha is not None:
            meta[f"model_sha256.{name}"] = sha.sha256
    return meta


def load_instrument(config: ServiceConfig) -> Instrument:
    """The configuration's instrument, with each instrument's ``home_q`` checked against it.

    :raises SettingsError: for a ``home_q`` of the wrong length or outside the joint limits.
    """
    instrument = (Instrument.from_file(config.instrument_description) if config.instrument_description
                  else Instrument.default())
    for settings in config.instruments:
        q = np.array(settings.home_q, dtype=np.float64)
        if q.shape != (instrument.dof,) or not instrument.within_limits(q):
            raise SettingsError(f"instrument {settings.name!r}: home_q: expected {instrument.dof} joint values "
                                f"inside the limits (mm, then rad), got {list(settings.home_q)}")
    return instrument


def serve(config: ServiceConfig, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set (or SIGINT/SIGTERM in the main thread); returns the exit code.

    :raises SettingsError: before anything starts, for settings the instrument refuses (:func:`load_instrument`)
        or a Zenoh configuration Zenoh refuses (its file missing or malformed, say).
    """
    stop = stop or threading.Event()
    instrument = load_instrument(config)
    init_log()
    try:
        zenoh_config = config.zenoh.build()
    except zenoh.ZError as err:
        where = f"zenoh config file {config.zenoh.config_file}" if config.zenoh.config_file else "zenoh settings"
        raise SettingsError(f"{where}: {err}") from None
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    solvers = {i.name: PolicySolver.load(i.model, instrument=instrument, polish=PolishConfig() if i.polish else None)
               for i in config.instruments}
    for solver in solvers.values():  # compile (or load the compiled) kernels before anyone waits on them
        solver.solve(instrument.fk(np.zeros(instrument.dof)), np.zeros(instrument.dof))
    recorder = Recorder(config.recorder, _metadata(config, solvers)).start()
    nodes: list[InstrumentNode] = []
    instruments = {name: s.instrument for name, s in solvers.items()}
    viz = LiveViz(recorder, instruments, every_step=config.viz == "steps").start() if config.viz != "off" else None
    session = zenoh.open(zenoh_config)
    try:
        sequence = _Sequence()
        for settings in config.instruments:
            nodes.append(InstrumentNode(settings, solvers[settings.name], session, config.prefix,
                                        recorder, sequence, viz).start())
        log.info("endo-ik %s ready: zenoh %s, listen %s, connect %s, prefix %s, recordings %s",
                 service_version(), config.zenoh.mode, list(config.zenoh.listen_endpoints),
                 list(config.zenoh.connect), config.prefix, config.recorder.folder)
        last = time.monotonic()
        while not stop.wait(0.2):
            if time.monotonic() - last >= config.summary_seconds:
                last = time.monotonic()
                for node in nodes:
                    w = node.take_window()
                    if w.requests or w.dropped:
                        d = w.as_dict()
                        log.info("%s: %d requests in %.0f s (reached %d, unreachable %d, failed %d, rejected %d), "
                                 "%d dropped, solve p50 %.0f µs p99 %.0f µs", node.name, w.requests,
                                 config.summary_seconds, w.reached, w.unreachable, w.failed, w.rejected, w.dropped,
                                 d["solve_us_p50"], d["solve_us_p99"])
        log.info("stopping")
    finally:
        for node in nodes:
            node.close()
        if viz is not None:
            viz.close()
        recorder.close()
        session.close()
        log.info("stopped; recordings: %s", ", ".join(str(p) for p in recorder.files))
    return 0
