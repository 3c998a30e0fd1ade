"""Helpers for tests that run the real service as a subprocess and talk to it over Zenoh on loopback."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import zenoh

from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.tools.spawn import ServiceProcess, accepts, client_config, free_port, start, stop

__all__ = ["Listener", "Service", "accepts", "client", "client_config", "free_port", "query", "start_service",
           "stop_service"]


Service = ServiceProcess


def start_service(tmp: Path, *extra: str, port: int | None = None, recordings: Path | None = None,
                  prefix: str | None = None, instrument: str | None = None, probe_config: Path | None = None,
                  timeout_s: float = 30.0) -> Service:
    """``endo-ik serve`` on a free loopback port, recording to ``tmp/recordings`` unless told otherwise;
    ready when ``prefix``/``instrument``'s status answers (see :func:`service.tools.spawn.start`)."""
    return start(recordings or tmp / "recordings", *extra, port=port,
                 log_path=tmp / f"service-{time.monotonic_ns()}.log", prefix=prefix, instrument=instrument,
                 probe_config=probe_config, timeout_s=timeout_s)


def stop_service(service: Service, sig: int = signal.SIGTERM, timeout: float = 10.0) -> float:
    return stop(service, sig, timeout)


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
def client(port: int, prefix: str = DEFAULT_PREFIX, instrument: str = DEFAULT_INSTRUMENT) -> Iterator[tuple]:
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
