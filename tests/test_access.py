"""Who may command: user/password authentication and access control, on the real service over loopback."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from service.core.rotations import quaternion_from_matrix
from service.edge import zenoh_config
from service.edge.wire import pack
from service.tools.spawn import client_config, free_port
from tests.zenoh_helpers import Listener, stop_service

ROOT = Path(__file__).parents[1]


def _secure_config(tmp_path: Path, port: int) -> Path:
    text = (ROOT / "config" / "zenoh-secure.json5").read_text()
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    text = text.replace("config/credentials.example.txt", str(ROOT / "config" / "credentials.example.txt"))
    path = tmp_path / "secure.json5"
    path.write_text(text)
    return path


def _client(port: int, user: str | None = None, password: str | None = None) -> zenoh.Config:
    config = client_config(port)
    if user:
        config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return config


def test_only_authenticated_clients_command_and_only_the_service_publishes_joints(tmp_path, instrument):
    port = free_port()
    config = _secure_config(tmp_path, port)
    # the usual readiness probe has no credentials: wait for the port and the log line instead
    svc = _start_secure(tmp_path, config, port)
    try:
        for user, password in ((None, None), ("surgeon-console", "wrong"), ("intruder", "change-me-console")):
            with pytest.raises(zenoh.ZError):
                zenoh.open(_client(port, user, password))
        joints, results = Listener(), Listener()
        with zenoh.open(_client(port, "monitor", "change-me-monitor")) as monitor, \
                zenoh.open(_client(port, "surgeon-console", "change-me-console")) as console:
            monitor.declare_subscriber("endo/ik/left/joints", joints)
            monitor.declare_subscriber("endo/ik/left/result", results)
            time.sleep(0.5)
            forged = pack({"id": "forged", "step": 0, "q": [20.0, 0.88, 0.88, 0.88, 0.88], "final": True,
                           "stamp_ns": 0})
            console.put("endo/ik/left/joints", forged)
            console.put("endo/ik/left/result", pack({"id": "forged", "status": "reached"}))
            T = instrument.fk(np.array([10.0, 0.2, 0.1, 0.1, 0.0]))
            target = {"id": "authorized", "position": T[:3, 3].tolist(),
                      "orientation": quaternion_from_matrix(T[:3, :3]).tolist()}
            console.put("endo/ik/left/target", pack(target))
            results.wait_for(lambda ms: any(m.get("id") == "authorized" for m in ms))
            time.sleep(0.3)
        assert all(m["id"] == "authorized" for m in joints.messages) and joints.messages
        assert [m["id"] for m in results.messages] == ["authorized"]
    finally:
        assert stop_service(svc) < 2.0


def _start_secure(tmp_path: Path, config: Path, port: int):
    import subprocess
    import sys

    from service.tools.spawn import ServiceProcess, accepts

    log_path = tmp_path / "secure.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--config", str(config),
                                 "--recordings", str(tmp_path / "rec")], stdout=log, stderr=subprocess.STDOUT)
    svc = ServiceProcess(proc, port, tmp_path / "rec", log_path)
    deadline = time.monotonic() + 30
    while not (accepts(port) and "ready" in log_path.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text()
        time.sleep(0.05)
    return svc


def test_the_example_config_is_documented_in_the_readme():
    readme = (ROOT / "README.md").read_text()
    assert "config/zenoh-secure.json5" in readme
    assert re.search(r"access\s+control", readme, flags=re.I)


def _certificates(folder: Path) -> None:
    """A CA, the service's certificate, two clients of that CA and one of another CA (openssl)."""
    import subprocess

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)

    def leaf(name: str, cn: str, ca: str) -> None:
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}-key.pem", "-out", f"{name}.csr",
            "-subj", f"/CN={cn}")
        (folder / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                             "extendedKeyUsage=serverAuth,clientAuth\n")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}-key.pem", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")

    for ca in ("ca", "rogue-ca"):
        run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}-key.pem", "-out", f"{ca}.pem",
            "-days", "2", "-subj", f"/CN={ca}")
    leaf("service", "localhost", "ca")
    leaf("console", "surgeon-console", "ca")
    leaf("monitor", "monitor", "ca")
    leaf("rogue", "surgeon-console", "rogue-ca")


def _tls_client(port: int, folder: Path, name: str | None) -> zenoh.Config:
    tls: dict = {"root_ca_certificate": str(folder / "ca.pem")}
    if name:
        tls.update(connect_certificate=str(folder / f"{name}.pem"), connect_private_key=str(folder / f"{name}-key.pem"),
                   enable_mtls=True)
    config = zenoh_config.client_config(f"tls/localhost:{port}")
    config.insert_json5("transport/link/tls", json.dumps(tls))
    return config


def test_over_tls_only_clients_with_a_certificate_of_our_ca_command(tmp_path, instrument):
    certs = tmp_path / "certs"
    certs.mkdir()
    _certificates(certs)
    port = free_port()
    text = (ROOT / "config" / "zenoh-tls.json5").read_text()
    text = text.replace("tls/localhost:7447", f"tls/localhost:{port}").replace('"certs/', f'"{certs}/')
    config = tmp_path / "tls.json5"
    config.write_text(text)
    svc = _start_secure(tmp_path, config, port)
    try:
        for name in (None, "rogue"):
            with pytest.raises(zenoh.ZError):
                zenoh.open(_tls_client(port, certs, name))
        joints, results = Listener(), Listener()
        with zenoh.open(_tls_client(port, certs, "monitor")) as monitor, \
                zenoh.open(_tls_client(port, certs, "console")) as console:
            monitor.declare_subscriber("endo/ik/left/joints", joints)
            monitor.declare_subscriber("endo/ik/left/result", results)
            time.sleep(0.5)
            console.put("endo/ik/left/joints", pack({"id": "forged", "step": 0, "q": [20.0, 0.88, 0.88, 0.88, 0.88],
                                                     "final": True, "stamp_ns": 0}))
            T = instrument.fk(np.array([10.0, 0.2, 0.1, 0.1, 0.0]))
            console.put("endo/ik/left/target", pack({"id": "over-tls", "position": T[:3, 3].tolist(),
                                                     "orientation": quaternion_from_matrix(T[:3, :3]).tolist()}))
            results.wait_for(lambda ms: any(m.get("id") == "over-tls" for m in ms))
            time.sleep(0.3)
        assert joints.messages and all(m["id"] == "over-tls" for m in joints.messages)
    finally:
        assert stop_service(svc) < 2.0
