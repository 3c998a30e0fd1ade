"""Several services behind one Zenoh router, and a health check that asks its own service only.

The router is ``endo-ik router`` (a zenoh-python session in router mode, in its own process); two service
processes, each serving its own instrument, connect to it as clients and listen nowhere; a client
reaches both through the router alone. When one service dies its liveliness token goes, and a query
to it ends in a clear time-out rather than a hang, while the other keeps answering.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from service.core.kinematics import Instrument
from service.edge.wire import pack, pose_fields
from tests.zenoh_helpers import client_config, free_port, query, start_service, stop_service

ROOT = Path(__file__).resolve().parents[1]

PREFIX = "endo/ik"


def _target(rid: str, q: np.ndarray) -> bytes:
    return pack({"id": rid, **pose_fields(Instrument.default().fk(q))})


def _alive(session: zenoh.Session, instrument: str, timeout: float = 2.0) -> bool:
    replies = session.liveliness().get(f"{PREFIX}/{instrument}/alive", timeout=timeout)
    return any(r.ok is not None for r in replies)


@contextmanager
def _router(tmp: Path, port: int, *extra: str) -> Iterator[subprocess.Popen]:
    """``endo-ik router`` on ``127.0.0.1:port``, ready when it says so; stopped with SIGTERM (exit 0)."""
    log = tmp / f"router-{port}.log"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "router", "--listen", f"tcp/127.0.0.1:{port}",
                                 *extra], stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while "router ready" not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        yield proc
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0, log.read_text()


@pytest.mark.timeout(180)
def test_a_client_reaches_two_services_through_a_router_and_a_dead_one_times_out_cleanly(tmp_path):
    port = free_port()
    with _router(tmp_path, port):  # no access control: loopback alone, so the services behind it are --insecure too
        behind = ("--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--insecure")
        # spawn.start waits on its own port: the services listen nowhere, so it is given the router's
        left = start_service(tmp_path / "a", "--instrument", "left", *behind, port=port, recordings=tmp_path / "a")
        right = start_service(tmp_path / "b", "--instrument", "right", *behind, port=port, recordings=tmp_path / "b")
        try:
            with zenoh.open(client_config(port, None)) as session:
                assert _alive(session, "left") and _alive(session, "right")
                q = np.array([8.0, 0.2, -0.1, 0.3, 0.1])
                for name in ("left", "right"):
                    ok, result = query(session, f"{PREFIX}/{name}/solve", _target(f"fleet-{name}", q))
                    assert ok and result["status"] == "reached" and result["instrument"] == name
                assert stop_service(left) < 2.0 and left.proc.returncode == 0
                deadline = time.monotonic() + 5.0
                while _alive(session, "left", timeout=0.5):
                    assert time.monotonic() < deadline, "the dead service's liveliness token stayed"
                began = time.monotonic()
                with pytest.raises(TimeoutError):
                    query(session, f"{PREFIX}/left/solve", _target("after-death", q), timeout=1.0)
                assert time.monotonic() - began < 3.0  # no hang past the query's own time-out
                ok, result = query(session, f"{PREFIX}/right/solve", _target("still-there", q))
                assert ok and result["status"] == "reached"
        finally:
            stop_service(left)
            stop_service(right)


def _health(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", "health", "--self", "--timeout", "2", *args],
                          capture_output=True, text=True)


@pytest.mark.timeout(120)
def test_health_self_asks_the_service_that_wrote_the_runtime_file_and_no_other(tmp_path):
    mine_file, other_file = tmp_path / "mine.json", tmp_path / "other.json"
    mine = start_service(tmp_path / "m", "--runtime-file", str(mine_file), recordings=tmp_path / "m")
    other = start_service(tmp_path / "o", "--runtime-file", str(other_file), recordings=tmp_path / "o")
    try:
        identity = json.loads(mine_file.read_text())
        assert identity["listen"] == [f"tcp/127.0.0.1:{mine.port}"] and identity["instruments"] == ["left"]
        healthy = _health("--runtime-file", str(mine_file))
        assert healthy.returncode == 0 and "healthy: left" in healthy.stdout, healthy.stdout + healthy.stderr
        # the other service answers on its own endpoint, but it is not the one that wrote the file
        impostor = _health("--runtime-file", str(mine_file), "--connect", f"tcp/127.0.0.1:{other.port}")
        assert impostor.returncode == 1 and "not by this service" in impostor.stdout, impostor.stdout
    finally:
        stop_service(mine)
        stop_service(other)
    assert not mine_file.exists() and not other_file.exists()
    gone = _health("--runtime-file", str(mine_file))
    assert gone.returncode == 1 and "no running service" in gone.stdout


def test_health_self_without_a_runtime_file_is_a_usage_error(tmp_path, monkeypatch):
    monkeypatch.delenv("ENDO_IK_RUNTIME_FILE", raising=False)
    done = _health()
    assert done.returncode == 2 and "--runtime-file" in done.stderr and len(done.stderr.splitlines()) == 1


def test_the_identity_reads_back_and_reaches_wildcard_listeners_on_loopback(tmp_path: Path):
    from service.edge.identity import Identity

    me = Identity("abc", 1, PREFIX, ("left",), ("tcp/0.0.0.0:7447", "tcp/[::]:7448", "tls/10.0.0.2:7449"))
    me.write(tmp_path / "id.json")
    back = Identity.read(tmp_path / "id.json")
    assert back == me
    assert back.loopback_endpoints() == ("tcp/127.0.0.1:7447", "tcp/[::1]:7448", "tls/10.0.0.2:7449")


def _client_file(tmp: Path, user: str, port: int) -> Path:
    """``config/clients/<user>.json5`` as shipped, pointed at the router on ``port``."""
    text = (ROOT / "config" / "clients" / f"{user}.json5").read_text()
    assert '"tcp/127.0.0.1:7447"' in text
    path = tmp / f"{user}.json5"
    path.write_text(text.replace('"tcp/127.0.0.1:7447"', f'"tcp/127.0.0.1:{port}"'))
    return path


@pytest.mark.timeout(180)
def test_a_router_with_the_secure_configuration_authenticates_and_holds_each_role_to_its_rules(tmp_path):
    """``endo-ik router --config config/zenoh-secure.json5``: the service behind it with its own identity, a console
    and a monitor with their shipped client configurations; an anonymous session is refused at the router, a
    monitor's target never reaches the service, the console's solve does."""
    port = free_port()
    secure = (ROOT / "config" / "zenoh-secure.json5").read_text()
    (tmp_path / "router.json5").write_text(secure.replace(
        '"credentials.example.txt"', json.dumps(str(ROOT / "config" / "credentials.example.txt"))))
    with _router(tmp_path, port, "--config", str(tmp_path / "router.json5")):
        service = start_service(tmp_path / "s", "--mode", "client", "--config",
                                str(_client_file(tmp_path, "endo-ik-service", port)), port=port,
                                recordings=tmp_path / "s", probe_config=_client_file(tmp_path, "monitor", port))
        try:
            with pytest.raises(zenoh.ZError):
                zenoh.open(client_config(port, None)).close()  # no credentials: the router refuses the session
            q = np.array([8.0, 0.2, -0.1, 0.3, 0.1])
            with zenoh.open(zenoh.Config.from_file(str(_client_file(tmp_path, "monitor", port)))) as monitor:
                monitor.put(f"{PREFIX}/left/target", _target("from-monitor", q))
            with zenoh.open(zenoh.Config.from_file(str(_client_file(tmp_path, "console-left", port)))) as console:
                ok, result = query(console, f"{PREFIX}/left/solve", _target("from-console", q))
                assert ok and result["status"] == "reached"
                ok, status = query(console, f"{PREFIX}/left/status", b"")
                assert ok and status["requests"] == 1  # the console's solve; the monitor's target never arrived
        finally:
            stop_service(service)
