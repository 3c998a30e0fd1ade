"""Secure by default: every hole an attacker on the network found, shown closed on the real service over loopback.

One test per hole: the default service (what ``make serve`` runs) refuses an anonymous session; a site's link is
encrypted and a rewritten byte breaks it; example credentials and readable secrets are refused beyond loopback; a
peer cannot learn another peer's locators through the service; a huge payload does not grow the service's memory;
a status flood does not delay solves; recordings and runtime files are private and never written through a link.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from service.core.kinematics import Instrument
from service.edge.access import MAX_MESSAGE_BYTES
from service.edge.exposure import is_loopback, judge
from service.edge.site import init_site, local_site
from service.edge.wire import pack, pose_fields
from service.tools.spawn import ServiceProcess, accepts, free_port, stop
from service.tools.spawn import client_config as local_client
from tests.zenoh_helpers import Listener, query, start_service, stop_service

ROOT = Path(__file__).resolve().parents[1]
INST = Instrument.default()
FORGED = {"id": "forged", "step": 0, "q": [20.0, 0.88, 0.88, 0.88, 0.88], "final": True, "stamp_ns": 0}


def _target(rid: str, q=(8.0, 0.2, -0.1, 0.3, 0.1)) -> bytes:
    return pack({"id": rid, **pose_fields(INST.fk(np.asarray(q, dtype=float)))})


def _anonymous(port: int, mode: str = "client") -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def _serve(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", "serve", *argv], capture_output=True, text=True,
                          timeout=timeout)


# -- 1. no anonymous command path in the default service -------------------------------------------------


def test_the_default_service_refuses_an_anonymous_session_and_serves_its_own_console(tmp_path):
    """Before: `endo-ik serve` with no option had no authentication; an anonymous session put a joint command that
    a robot's subscriber received, answered `solve` as the service and declared a fake `alive` token."""
    svc = start_service(tmp_path)
    try:
        with pytest.raises(zenoh.ZError):
            zenoh.open(_anonymous(svc.port)).close()  # a client without credentials: refused
        with zenoh.open(local_client(svc.port, "robot")) as robot, \
                zenoh.open(local_client(svc.port, "console")) as console, \
                zenoh.open(_anonymous(svc.port, "peer")) as stranger:  # a peer opens, and never gets a link
            received = Listener()
            robot.declare_subscriber("endo/ik/left/joints", received)
            time.sleep(0.3)
            stranger.put("endo/ik/left/joints", pack(FORGED))
            with pytest.raises(TimeoutError):
                query(stranger, "endo/ik/left/solve", _target("stranger"), timeout=1.0)
            console.put("endo/ik/left/joints", pack(FORGED))  # a console may not command joints either
            ok, result = query(console, "endo/ik/left/solve", _target("console"))
            assert ok and result["status"] == "reached"
            received.wait_for(lambda ms: any(m["id"] == "console" and m["final"] for m in ms))
            time.sleep(0.3)
            assert [m for m in received.messages if m["id"] == "forged"] == []
    finally:
        stop_service(svc)
    folder = local_site().folder
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in folder.rglob("*") if p.is_file())


def test_listening_beyond_this_host_without_encryption_or_access_control_is_refused(tmp_path):
    port = free_port()
    done = _serve("--listen", f"tcp/0.0.0.0:{port}", "--recordings", str(tmp_path / "rec"))
    assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
    assert "tcp/0.0.0.0" in done.stderr and "not encrypted" in done.stderr and "endo-ik site init" in done.stderr
    assert not (tmp_path / "rec").exists()
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tls/localhost:1") and is_loopback("tcp/[::1]:2")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tcp/[::]:7447")
    assert not is_loopback("tcp/10.1.2.3:1")


def test_insecure_is_a_loud_opt_out(tmp_path):
    svc = start_service(tmp_path, "--insecure")
    try:
        with zenoh.open(_anonymous(svc.port)) as anyone:
            ok, result = query(anyone, "endo/ik/left/solve", _target("anyone"))
            assert ok and result["status"] == "reached"
    finally:
        stop_service(svc)
    assert "INSECURE" in svc.log() and "anyone who reaches" in svc.log()


# -- 2. confidentiality and integrity on a site's links ---------------------------------------------------


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("site") / "site"
    init_site(folder, ["localhost"], instruments=("left", "right"))
    return folder


def _site_config(site: Path, user: str, endpoint: str, **extra: object) -> zenoh.Config:
    kind = "services" if user.startswith("service-") else "clients"
    path = site / kind / user / "client.json5"
    config = zenoh.Config.from_file(str(path))
    for key in ("root_ca_certificate", "connect_certificate", "connect_private_key"):
        value = json.loads(config.get_json(f"transport/link/tls/{key}"))
        config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(path.parent / value)))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for key, value in extra.items():
        config.insert_json5(key, json.dumps(value))
    return config


@contextmanager
def _site_service(site: Path, tmp: Path, user: str = "service-left", instrument: str = "left",
                  *argv: str) -> Iterator[ServiceProcess]:
    port = free_port()
    log = tmp / f"{user}-{port}.log"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--config",
                                 str(site / "services" / user / "service.json5"), "--listen",
                                 f"tls/127.0.0.1:{port}", "--instrument", instrument,
                                 "--recordings", str(tmp / f"rec-{port}"), *argv], stdout=out, stderr=subprocess.STDOUT)
    service = ServiceProcess(proc, port, tmp / f"rec-{port}", log)
    deadline = time.monotonic() + 60
    while not (accepts(port) and " ready: " in log.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)
    try:
        yield service
    finally:
        stop(service)


class Relay:
    """A TCP relay on loopback between a client and the service: it keeps every byte, and can rewrite one."""

    def __init__(self, to_port: int, flip_after: int | None = None) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.to_port, self.flip_after = to_port, flip_after
        self.captured = bytearray()
        self.flipped = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.to_port))
            threading.Thread(target=self._pipe, args=(client, upstream, True), daemon=True).start()
            threading.Thread(target=self._pipe, args=(upstream, client, False), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket, outbound: bool) -> None:
        try:
            while data := src.recv(65536):
                if outbound and self.flip_after is not None and not self.flipped and \
                        len(self.captured) + len(data) > self.flip_after:
                    i = max(self.flip_after - len(self.captured), 0)
                    data = data[:i] + bytes([data[i] ^ 0x01]) + data[i + 1:]
                    self.flipped = True
                self.captured += data
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.close()
                except OSError:
                    pass

    def close(self) -> None:
        self.server.close()


def test_a_sites_link_is_encrypted_and_a_rewritten_byte_breaks_the_session(site, tmp_path):
    """Before: usrpwd over TCP carried the user name, the target and the reply in clear, and a target rewritten in
    transit came back `reached` for the wrong pose."""
    with _site_service(site, tmp_path) as svc:
        relay = Relay(svc.port)
        try:
            config = _site_config(site, "console-left", f"tls/localhost:{relay.port}")
            with zenoh.open(config) as console:
                ok, result = query(console, "endo/ik/left/solve", _target("secret-target-7f3a"))
                assert ok and result["status"] == "reached"
        finally:
            relay.close()
        captured = bytes(relay.captured)
        assert len(captured) > 1000
        for plain in (b"secret-target-7f3a", b"console-left", b"endo/ik/left", b"position", b"reached"):
            assert plain not in captured, plain
        # the same request again, one byte of the client's stream flipped after the handshake
        tampered = Relay(svc.port, flip_after=len(captured) // 2)
        try:
            with pytest.raises((zenoh.ZError, TimeoutError)):
                with zenoh.open(_site_config(site, "console-left", f"tls/localhost:{tampered.port}")) as console:
                    for i in range(20):  # past the flipped byte, the TLS record fails its check and the link dies
                        ok, result = query(console, "endo/ik/left/solve", _target(f"tampered-{i}"), timeout=2.0)
                        assert ok
        finally:
            tampered.close()
        assert tampered.flipped


def test_a_site_serves_each_role_and_refuses_anyone_else(site, tmp_path):
    with _site_service(site, tmp_path) as svc:
        endpoint = f"tls/localhost:{svc.port}"
        with pytest.raises(zenoh.ZError):
            zenoh.open(_anonymous(svc.port)).close()  # no certificate
        with zenoh.open(_site_config(site, "console-left", endpoint)) as console:
            ok, result = query(console, "endo/ik/left/solve", _target("left"))
            assert ok and result["status"] == "reached"
        with zenoh.open(_site_config(site, "console-right", endpoint)) as other:
            with pytest.raises(TimeoutError):  # right's console is no console of left
                query(other, "endo/ik/left/solve", _target("right"), timeout=1.0)
        with zenoh.open(_site_config(site, "monitor", endpoint)) as monitor:
            ok, status = query(monitor, "endo/ik/left/status", b"")
            assert ok and status["requests"] == 1


def test_a_service_identity_serves_its_own_instruments_only(site, tmp_path):
    done = _serve("--config", str(site / "services" / "service-left" / "service.json5"), "--listen",
                  f"tls/127.0.0.1:{free_port()}", "--instrument", "right", "--recordings", str(tmp_path / "rec"))
    assert done.returncode == 2 and "identity 'service-left' may serve left only, not right" in done.stderr


# -- 3. no shipped secret in use ---------------------------------------------------------------------------


def test_example_credentials_and_readable_secrets_are_refused_beyond_loopback(site, tmp_path):
    """Before: the secure example config started with `change-me` passwords from a world-readable file."""
    done = _serve("--config", str(ROOT / "config" / "zenoh-secure.json5"), "--listen", f"tcp/0.0.0.0:{free_port()}",
                  "--recordings", str(tmp_path / "rec"))
    assert done.returncode == 2 and "example credentials" in done.stderr, done.stderr
    copy = tmp_path / "site"
    shutil.copytree(site, copy)
    key = copy / "services" / "service-left" / "key.pem"
    key.chmod(0o644)
    done = _serve("--config", str(copy / "services" / "service-left" / "service.json5"), "--listen",
                  f"tls/0.0.0.0:{free_port()}", "--instrument", "left", "--recordings", str(tmp_path / "rec"))
    assert done.returncode == 2 and f"{key} holds secrets and others may read it" in done.stderr, done.stderr
    findings = judge(json.loads(json.dumps({"access_control": {"enabled": True}})), ["tcp/127.0.0.1:1"], ["left"],
                     "endo/ik")
    assert findings.refusals == ()  # on loopback alone: warnings, never refusals


def test_a_site_is_private_and_never_made_twice(site):
    assert stat.S_IMODE(site.stat().st_mode) == 0o700
    for path in site.rglob("*"):
        assert stat.S_IMODE(path.stat().st_mode) == (0o700 if path.is_dir() else 0o600), path
    with pytest.raises(FileExistsError):
        init_site(site, ["localhost"])
    for config in site.rglob("*.json5"):
        text = json.loads(config.read_text().split("\n", 2)[2])
        assert text["scouting"]["gossip"]["enabled"] is False
        assert text["transport"]["link"]["rx"]["max_message_size"] == MAX_MESSAGE_BYTES


# -- 4. peers cannot route around the rules ----------------------------------------------------------------


def _forged_reaches_a_robot_peer(site: Path, tmp: Path, service_folder: str) -> bool:
    """A robot and a monitor as peers beside the service (not as the site's clients, which listen nowhere); the
    robot listens with a certificate valid for this host. Whether the monitor's forged joint command reaches it."""
    with _site_service(site, tmp, service_folder) as svc:
        endpoint = f"tls/localhost:{svc.port}"
        robot = _site_config(site, "robot-left", endpoint, mode="peer")
        robot.insert_json5("listen/endpoints", json.dumps([f"tls/localhost:{free_port()}"]))
        for key, file in (("listen_certificate", "cert.pem"), ("listen_private_key", "key.pem")):
            robot.insert_json5(f"transport/link/tls/{key}", json.dumps(str(site / "router" / file)))
        robot.insert_json5("scouting/gossip/enabled", "true")  # the peers would gossip; the service relays or not
        monitor = _site_config(site, "monitor", endpoint, mode="peer")
        monitor.insert_json5("scouting/gossip/enabled", "true")
        with zenoh.open(robot) as robot_session, zenoh.open(monitor) as monitor_session:
            received = Listener()
            robot_session.declare_subscriber("endo/ik/left/joints", received)
            time.sleep(2.0)  # time enough for gossip to connect the peers
            monitor_session.put("endo/ik/left/joints", pack(FORGED))
            time.sleep(0.5)
            return bool(received.messages)


def test_a_peer_learns_no_other_peers_locator_through_the_service(site, tmp_path):
    """Before: the service gossiped peers' locators; a monitor peer connected straight to a robot's peer and its
    forged joint command reached the robot, where no access rule applies. The same with gossip on shows it."""
    assert not _forged_reaches_a_robot_peer(site, tmp_path, "service-left")
    gossiping = site / "services" / "service-gossip"
    shutil.copytree(site / "services" / "service-left", gossiping)
    text = (gossiping / "service.json5").read_text()
    gossip = text.replace('"gossip": {"enabled": false}', '"gossip": {"enabled": true}')
    (gossiping / "service.json5").write_text(gossip)
    try:
        assert _forged_reaches_a_robot_peer(site, tmp_path, "service-gossip")
    finally:
        shutil.rmtree(gossiping)


# -- 5. bounded per client -------------------------------------------------------------------------------


@pytest.mark.slow  # 1 GiB sent over loopback (about 20 s)
@pytest.mark.timeout(300)
def test_huge_solves_leave_the_services_memory_where_it_was(tmp_path):
    """Before: 30 `solve` queries of 100 MiB took the service from 565 MiB to 4.76 GiB (on average 140 MiB kept per
    query: ten of them would keep fourteen times the bar)."""
    svc = start_service(tmp_path)
    try:
        with zenoh.open(local_client(svc.port, "console")) as console:
            ok, _ = query(console, "endo/ik/left/solve", _target("before"))
            assert ok
            before = svc.rss_mib()
            huge = b"\x00" * (100 * 2**20)
            peak = before
            for _ in range(10):
                list(console.get("endo/ik/left/solve", payload=huge, timeout=2.0))
                peak = max(peak, svc.rss_mib())
        with zenoh.open(local_client(svc.port, "console")) as console:  # the service serves the next client
            ok, result = query(console, "endo/ik/left/solve", _target("after"))
            assert ok and result["status"] == "reached"
        assert peak - before < 100, (before, peak)
    finally:
        stop_service(svc)


def test_a_status_flood_never_makes_a_solve_busy(tmp_path):
    """Before: a monitor's status flood filled the one query queue and consoles' solves failed `busy`."""
    svc = start_service(tmp_path)
    try:
        with zenoh.open(local_client(svc.port, "monitor")) as monitor, \
                zenoh.open(local_client(svc.port, "console")) as console:
            answered: list[int] = []
            for _ in range(2000):  # far more than any queue holds, without waiting for one answer
                monitor.get("endo/ik/left/status", lambda reply: answered.append(1), timeout=10.0)
            results = [query(console, "endo/ik/left/solve", _target(f"during-{i}")) for i in range(20)]
            assert all(ok and r["status"] == "reached" for ok, r in results), [r.get("message") for _, r in results]
    finally:
        stop_service(svc)


# -- 6. private files ----------------------------------------------------------------------------------------


def test_recordings_and_the_runtime_file_are_private_and_not_written_through_a_link(tmp_path):
    """Before: recordings were 0644 and the runtime file's temporary `.<name>.<pid>` was written through a planted
    symbolic link."""
    runtime = tmp_path / "run" / "serve.json"
    runtime.parent.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("untouched")
    for pid in range(os.getpid(), os.getpid() + 200):  # the old temporary names, every pid the service might get
        (runtime.parent / f".{runtime.name}.{pid}").symlink_to(victim)
    svc = start_service(tmp_path, "--runtime-file", str(runtime))
    try:
        assert json.loads(runtime.read_text())["pid"] == svc.proc.pid
        assert stat.S_IMODE(runtime.stat().st_mode) == 0o600 and not runtime.is_symlink()
        with zenoh.open(local_client(svc.port, "console")) as console:
            assert query(console, "endo/ik/left/solve", _target("private"))[0]
    finally:
        stop_service(svc)
    assert victim.read_text() == "untouched"
    files = list(svc.recordings.glob("*.mcap"))
    assert files and all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files)
    assert stat.S_IMODE(svc.recordings.stat().st_mode) & 0o077 == 0


def test_msgpack_of_the_status_reply_is_unchanged_for_an_allowed_monitor(tmp_path):
    svc = start_service(tmp_path)
    try:
        with zenoh.open(local_client(svc.port, "monitor")) as monitor:
            replies = list(monitor.get("endo/ik/left/status", timeout=5.0))
            assert replies and replies[0].ok is not None
            assert msgpack.unpackb(replies[0].ok.payload.to_bytes())["instrument"] == "left"
    finally:
        stop_service(svc)
