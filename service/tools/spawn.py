"""Run the real service as a child process on a loopback port: for benchmarks, scripted sessions, tests.

:func:`start` returns once the instrument's status queryable answers; :func:`stop` sends a signal and
waits. Clients open with :func:`client_config` (client mode, multicast scouting off, one endpoint).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def accepts(port: int) -> bool:
    """Whether something listens on ``127.0.0.1:port``."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def client_config(port: int) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


@dataclass
class ServiceProcess:
    proc: subprocess.Popen
    port: int
    recordings: Path
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text()


def start(recordings: Path, *extra: str, port: int | None = None, log_path: Path | None = None,
          flush_seconds: float = 0.2, timeout_s: float = 30.0) -> ServiceProcess:
    """``endo-ik serve`` on ``127.0.0.1:port`` (a free one by default), ready when it returns."""
    port = port or free_port()
    log_path = log_path or recordings.parent / f"service-{port}-{time.monotonic_ns()}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "service.cli", "serve", "--listen", f"tcp/127.0.0.1:{port}",
           "--recordings", str(recordings), "--flush-seconds", str(flush_seconds), *extra]
    with log_path.open("w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    service = ServiceProcess(proc, port, recordings, log_path)
    instrument = extra[extra.index("--instrument") + 1].split("=")[0] if "--instrument" in extra else "left"
    deadline = time.monotonic() + timeout_s
    while not accepts(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop(service)
            raise RuntimeError(f"service did not listen on {port} (exit {proc.returncode}):\n{service.log()}")
        time.sleep(0.05)
    with zenoh.open(client_config(port)) as session:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"service exited with {proc.returncode}:\n{service.log()}")
            if any(r.ok is not None for r in session.get(f"endo/ik/{instrument}/status", timeout=1.0)):
                return service
            time.sleep(0.1)
    stop(service)
    raise RuntimeError(f"service did not answer within {timeout_s} s:\n{service.log()}")


def stop(service: ServiceProcess, sig: int = signal.SIGTERM, timeout: float = 10.0) -> float:
    """Send ``sig`` and wait; returns the seconds it took to exit."""
    t0 = time.monotonic()
    if service.proc.poll() is None:
        service.proc.send_signal(sig)
        try:
            service.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            service.proc.kill()
            service.proc.wait()
    return time.monotonic() - t0
