"""Helpers for tests that run the real service as a subprocess and talk to it over Zenoh on loopback."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _accepts(port: int) -> bool:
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
class Service:
    proc: subprocess.Popen
    port: int
    recordings: Path
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text()


def start_service(tmp: Path, *extra: str, port: int | None = None, recordings: Path | None = None) -> Service:
    """``endo-ik serve`` on a free loopback port; returns once its status queryable answers."""
    port = port or free_port()
    recordings = recordings or tmp / "recordings"
    log_path = tmp / f"service-{port}-{time.monotonic_ns()}.log"
    cmd = [sys.executable, "-m", "service.cli", "serve", "--listen", f"tcp/127.0.0.1:{port}",
           "--recordings", str(recordings), "--flush-seconds", "0.2", *extra]
    with log_path.open("w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    service = Service(proc, port, recordings, log_path)
    instrument = extra[extra.index("--instrument") + 1].split("=")[0] if "--instrument" in extra else "left"
    deadline = time.monotonic() + 30
    while not _accepts(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_service(service)
            raise RuntimeError(f"service did not listen on {port} (exit {proc.returncode}):\n{service.log()}")
        time.sleep(0.05)
    with zenoh.open(client_config(port)) as session:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"service exited with {proc.returncode}:\n{service.log()}")
            replies = list(session.get(f"endo/ik/{instrument}/status", timeout=1.0))
            if any(r.ok is not None for r in replies):
                return service
            time.sleep(0.1)
    stop_service(service)
    raise RuntimeError(f"service did not answer within 30 s:\n{service.log()}")


def stop_service(service: Service, sig: int = signal.SIGTERM, timeout: float = 10.0) -> float:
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


@dataclass
class Listener:
    """Everything received on one key, bytes and decoded, with an event per new message."""

    raw: list[bytes] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    changed: threading.Condition = field(default_factory=threading.Condition)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.changed:
            self.raw.append(sample.payload.to_bytes())
            self.changed.notify_all()

    @property
    def messages(self) -> list[dict]:
        with self.changed:
            return [msgpack.unpackb(b) for b in self.raw]

    def wait_for(self, predicate, timeout: float = 20.0) -> list[dict]:
        deadline = time.monotonic() + timeout
        with self.changed:
            while True:
                msgs = [msgpack.unpackb(b) for b in self.raw]
                if predicate(msgs):
                    return msgs
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"condition not met within {timeout} s; have {len(msgs)} messages")
                self.changed.wait(left)


@contextmanager
def client(port: int, prefix: str = "endo/ik", instrument: str = "left") -> Iterator[tuple]:
    """A client session subscribed to joints and result; yields ``(session, joints, results)``."""
    joints, results = Listener(), Listener()
    with zenoh.open(client_config(port)) as session:
        session.declare_subscriber(f"{prefix}/{instrument}/joints", joints)
        session.declare_subscriber(f"{prefix}/{instrument}/result", results)
        time.sleep(0.3)  # subscriptions propagate to the service
        yield session, joints, results


def query(session: zenoh.Session, key: str, payload: bytes, timeout: float = 20.0) -> tuple[bool, dict]:
    """One get; returns ``(ok, decoded reply)``."""
    for reply in session.get(key, payload=payload, encoding="application/msgpack", timeout=timeout):
        if reply.ok is not None:
            return True, msgpack.unpackb(reply.ok.payload.to_bytes())
        return False, msgpack.unpackb(reply.err.payload.to_bytes())
    raise TimeoutError(f"no reply on {key}")
