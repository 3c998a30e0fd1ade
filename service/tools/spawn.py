"""Run the real service as a child process on a loopback port: for benchmarks, scripted sessions, tests.

:func:`start` returns once the instrument's status queryable answers; :func:`stop` sends a signal and
waits. Clients open with :func:`client_config` (client mode, multicast scouting off, one endpoint).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from service.edge import zenoh_config
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.site import existing_local_site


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


def loopback(port: int) -> str:
    """The TCP endpoint ``127.0.0.1:port``."""
    return f"tcp/127.0.0.1:{port}"


def client_config(port: int, user: str | None = "console") -> zenoh.Config:
    """A client of the service on ``127.0.0.1:port``: the local demo's ``user`` (``console``, ``robot``,
    ``monitor``: :mod:`service.edge.site`, what a service started with no Zenoh configuration admits), or an
    anonymous one (``user`` ``None``, or where no local demo was made: a service started with ``--insecure``)."""
    site = existing_local_site()
    if site is None or user is None:
        return zenoh_config.client_config(loopback(port))
    return zenoh_config.zenoh_config("client", connect=(loopback(port),), config_file=site.client_config(user))


@dataclass
class ServiceProcess:
    proc: subprocess.Popen
    port: int
    recordings: Path
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text()

    def rss_mib(self) -> float:
        """The process's resident memory, MiB (``/proc``; NaN where there is none)."""
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return float("nan")


def start(recordings: Path, *extra: str, port: int | None = None, log_path: Path | None = None,
          flush_seconds: float = 0.2, timeout_s: float = 120.0, prefix: str | None = None,
          instrument: str | None = None, probe_config: Path | None = None) -> ServiceProcess:
    """``endo-ik serve`` on ``127.0.0.1:port`` (a free one by default), ready when it returns: when the
    status of ``prefix``/``instrument`` answers (by default those of ``--prefix`` and the first
    ``--instrument`` among ``extra``, else the defaults; name them when a ``--settings`` file says).
    ``timeout_s`` leaves room for the first start after an edit of a compiled kernel (the kernels compiled
    again: 30-80 s on a 2-core machine; ``endo-ik warm-up`` does it beforehand).

    :param probe_config: the Zenoh client configuration the readiness probe opens its session with (a user's,
        where access control refuses an anonymous one); default a plain client of ``127.0.0.1:port``."""
    port = port or free_port()
    log_path = log_path or recordings.parent / f"service-{port}-{time.monotonic_ns()}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "service.cli", "serve", "--listen", loopback(port),
           "--recordings", str(recordings), "--flush-seconds", str(flush_seconds), *extra]
    with log_path.open("w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    service = ServiceProcess(proc, port, recordings, log_path)
    instrument = instrument or _option(extra, "--instrument", DEFAULT_INSTRUMENT).split("=")[0]
    prefix = prefix or _option(extra, "--prefix", DEFAULT_PREFIX)
    deadline = time.monotonic() + timeout_s
    while not accepts(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop(service)
            raise RuntimeError(f"service did not listen on {port} (exit {proc.returncode}):\n{service.log()}")
        time.sleep(0.05)
    probe = zenoh.Config.from_file(str(probe_config)) if probe_config is not None else \
        client_config(port, None if "--insecure" in extra else "monitor")
    with zenoh.open(probe) as session:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"service exited with {proc.returncode}:\n{service.log()}")
            if any(r.ok is not None for r in session.get(f"{prefix}/{instrument}/status", timeout=1.0)):
                return service
            time.sleep(0.1)
    stop(service)
    raise RuntimeError(f"service did not answer within {timeout_s} s:\n{service.log()}")


def _option(args: tuple[str, ...], name: str, default: str) -> str:
    """The value of the first ``name`` option among ``args`` (``--name VALUE``), else ``default``."""
    return args[args.index(name) + 1] if name in args[:-1] else default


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
