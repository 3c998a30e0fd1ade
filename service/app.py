"""``endo-ik serve``: the service process. Configuration in, one Zenoh session, one node per instrument.

Zenoh configuration, in order: Zenoh's defaults; the file of ``--config`` (or ``ZENOH_CONFIG``); then
the service's settings (mode, listen, connect, multicast scouting off unless ``--scout``). Without
any option the service is a peer listening on ``tcp/127.0.0.1:7447``, announcing itself nowhere.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import zenoh

from service.fused import PolishConfig
from service.kinematics import Instrument
from service.node import InstrumentNode, InstrumentSettings, _Sequence
from service.recorder import Recorder, RecorderConfig
from service.solver import PolicySolver
from service.viz import LiveViz

log = logging.getLogger("endo_ik.serve")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class ZenohSettings:
    """:param mode: peer, client or router. :param listen, connect: endpoints (``tcp/host:port``).
    :param config_file: a Zenoh JSON5 file applied first. :param scout: allow multicast scouting."""

    mode: str = "peer"
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    scout: bool = False

    def build(self) -> zenoh.Config:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"--mode: expected peer, client or router, got {self.mode!r}")
        config = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        if self.listen and self.mode != "client":
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.scout))
        return config


@dataclass(frozen=True)
class InstrumentSpec:
    """An instrument to serve: its id and its model (``None``: the shipped one)."""

    name: str
    model: Path | None = None
    polish: bool = False

    @classmethod
    def parse(cls, text: str) -> InstrumentSpec:
        """``NAME`` or ``NAME=MODEL.onnx``; NAME is one key chunk (letters, digits, ``_``, ``-``)."""
        name, _, model = text.partition("=")
        if not name or not all(c.isalnum() or c in "_-" for c in name):
            raise ValueError(
                f"--instrument: expected NAME or NAME=MODEL with NAME of letters, digits, _ or -, got {text!r}"
            )
        return cls(name, Path(model) if model else None)


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``serve`` needs, built once from the command line."""

    prefix: str = "endo/ik"
    instruments: tuple[InstrumentSpec, ...] = (InstrumentSpec("left"),)
    recordings: Path = Path("recordings")
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    rotate_bytes: int = 256 * 1024 * 1024
    rotate_seconds: float = 3600.0
    flush_seconds: float = 1.0
    summary_seconds: float = 10.0
    instrument_description: Path | None = None
    viz: str = "off"  # Foxglove channels: "final" (per request), "steps" (every command), "off"

    def __post_init__(self) -> None:
        if not self.prefix or self.prefix.startswith("/") or self.prefix.endswith("/") or any(
            c in self.prefix for c in "*$?#"
        ):
            raise ValueError(f"--prefix: expected a key expression like endo/ik, got {self.prefix!r}")
        names = [i.name for i in self.instruments]
        if len(set(names)) != len(names):
            raise ValueError(f"--instrument: each instrument once, got {names}")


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
        "configuration": json.dumps(asdict(config), default=str, sort_keys=True),
    }
    for name, solver in solvers.items():
        meta[f"model.{name}"] = solver.model_id
        meta[f"formulation.{name}"] = solver.formulation.to_json()
        sha = getattr(solver.policy, "info", None)
        if sha is not None:
            meta[f"model_sha256.{name}"] = sha.sha256
    return meta


def serve(config: ServiceConfig, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set (or SIGINT/SIGTERM in the main thread); returns the exit code."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    instrument = (Instrument.from_file(config.instrument_description) if config.instrument_description
                  else Instrument.default())
    solvers = {spec.name: PolicySolver.load(spec.model, instrument=instrument,
                                            polish=PolishConfig() if spec.polish else None)
               for spec in config.instruments}
    for solver in solvers.values():  # compile (or load the compiled) kernels before anyone waits on them
        solver.solve(instrument.fk(np.zeros(instrument.dof)), np.zeros(instrument.dof))
    recorder = Recorder(RecorderConfig(config.recordings, config.rotate_bytes, config.rotate_seconds,
                                       config.flush_seconds), _metadata(config, solvers)).start()
    nodes: list[InstrumentNode] = []
    instruments = {name: s.instrument for name, s in solvers.items()}
    viz = LiveViz(recorder, instruments, every_step=config.viz == "steps").start() if config.viz != "off" else None
    session = zenoh.open(config.zenoh.build())
    try:
        sequence = _Sequence()
        for spec in config.instruments:
            nodes.append(InstrumentNode(InstrumentSettings(spec.name), solvers[spec.name], session, config.prefix,
                                        recorder, sequence, viz).start())
        log.info("endo-ik %s ready: zenoh %s, listen %s, connect %s, prefix %s, recordings %s",
                 service_version(), config.zenoh.mode, list(config.zenoh.listen), list(config.zenoh.connect),
                 config.prefix, config.recordings)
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


def default_recordings() -> Path:
    return Path(os.environ.get("ENDO_IK_RECORDINGS", "recordings"))
