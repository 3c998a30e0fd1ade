"""The Docker image's commands, run outside Docker.

No Docker engine runs here, so this test reads the Dockerfile and runs its own `RUN python -m pip
install`, `ENTRYPOINT` + `CMD` and `HEALTHCHECK` commands in a fresh virtual environment (a site made by it in
place of the mounted one, and a free loopback port, so that the test never collides with anything on 7447);
there, without torch, `endo-ik --help` still lists the training commands and `endo-ik train` says what to install.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from service.tools.spawn import accepts, free_port

ROOT = Path(__file__).parents[1]


def dockerfile() -> dict[str, Any]:
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    installs = re.findall(r"^RUN (python -m pip install .*)$", text, flags=re.M)
    assert installs, "Dockerfile has no `RUN python -m pip install` line"
    out: dict[str, Any] = {"installs": [i.split() for i in installs]}
    env = re.search(r"^ENV (.*)$", text, flags=re.M)
    assert env, "Dockerfile has no ENV line"
    out["env"] = dict(item.split("=", 1) for item in env.group(1).split())
    for name in ("ENTRYPOINT", "CMD"):
        m = re.search(rf"^{name} (\[.*\])$", text, flags=re.M)
        assert m, f"Dockerfile has no exec-form {name}"
        out[name.lower()] = json.loads(m.group(1))
    m = re.search(r"^HEALTHCHECK .*CMD (\[.*\])$", text, flags=re.M)
    assert m, "Dockerfile has no exec-form HEALTHCHECK"
    out["health"] = json.loads(m.group(1))
    user = re.search(r"^USER (\S+)$", text, flags=re.M)
    assert user and user.group(1) != "root"
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", text, flags=re.M)
    assert re.search(r"^FROM \$\{BASE_IMAGE\}$", text, flags=re.M)
    return out


def test_dockerfile_is_exec_form_non_root_and_serves_endo_ik():
    d = dockerfile()
    assert d["entrypoint"] == ["endo-ik", "serve"]
    assert "ZENOH_CONFIG=/etc/endo-ik/service.json5" in (ROOT / "Dockerfile").read_text()  # a site's, mounted
    assert d["cmd"] == ["--recordings", "/data/recordings"]  # what arguments after the image name replace
    assert d["health"][:5] == ["endo-ik", "health", "--self", "--config", "/etc/endo-ik/client.json5"]
    assert d["installs"][0][-2:] == ["-r", "requirements/service.txt"]  # exact versions first
    assert d["installs"][-1][-2:] == ["--no-deps", "."]  # then the project, resolving nothing again
    assert d["env"]["ENDO_IK_RUNTIME_FILE"] and d["env"]["NUMBA_CACHE_DIR"]


@pytest.mark.slow  # a clean virtual environment installed from the lock (about 70 s)
@pytest.mark.timeout(900)
def test_the_images_install_start_and_health_commands_work_in_a_clean_venv(tmp_path):
    d = dockerfile()
    app = tmp_path / "app"
    app.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, app / name)
    for folder in ("requirements", "service", "training", "schemas"):
        shutil.copytree(ROOT / folder, app / folder, ignore=shutil.ignore_patterns("__pycache__"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    bin_ = venv / "bin"
    for install in d["installs"]:
        subprocess.run([str(bin_ / "python"), *install[1:]], cwd=app, check=True, capture_output=True, timeout=800)
    # the image's environment: its kernel cache and runtime file, here under tmp_path
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba"), "ENDO_IK_RUNTIME_FILE": str(tmp_path / "id.json"),
           "ZENOH_CONFIG": str(tmp_path / "site" / "services" / "service-left" / "service.json5")}
    warm = subprocess.run([str(bin_ / "endo-ik"), "warm-up"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert warm.returncode == 0 and "reached" in warm.stdout, warm.stdout + warm.stderr
    assert list((tmp_path / "numba").rglob("*.nbc")), "warm-up wrote no compiled kernels into NUMBA_CACHE_DIR"
    no_torch = subprocess.run([str(bin_ / "python"), "-c", "import torch"], capture_output=True)
    assert no_torch.returncode != 0, "torch must not be installed in the service image"
    listed = subprocess.run([str(bin_ / "endo-ik"), "--help"], capture_output=True, text=True)
    assert listed.returncode == 0 and "train" in listed.stdout and "export" in listed.stdout, listed.stderr
    assert listed.stderr == ""
    train = subprocess.run([str(bin_ / "endo-ik"), "train", "--timesteps", "1"], capture_output=True, text=True,
                           cwd=tmp_path)
    assert train.returncode == 2 and train.stdout == ""
    assert len(train.stderr.splitlines()) == 1 and "pip install 'endo-ik[train]'" in train.stderr, train.stderr
    site = tmp_path / "site"  # the site the image is given: made by the clean install, mounted in its place
    made = subprocess.run([str(bin_ / "endo-ik"), "site", "init", str(site)], capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    identity = str(site / "services" / "service-left")
    port = free_port()
    cmd = [c.replace("/data/recordings", str(tmp_path / "rec")) for c in d["cmd"]]
    cmd += ["--listen", f"tls/127.0.0.1:{port}", "--instrument", "left"]
    log = (tmp_path / "serve.log").open("w")
    proc = subprocess.Popen([str(bin_ / d["entrypoint"][0]), *d["entrypoint"][1:], *cmd], cwd=tmp_path,
                            stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 60
        while not accepts(port):
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "serve.log").read_text()
            time.sleep(0.1)
        health = [str(bin_ / d["health"][0]), *(c.replace("/etc/endo-ik", identity) for c in d["health"][1:])]
        for _ in range(20):
            ok = subprocess.run(health, capture_output=True, text=True, env=env)
            if ok.returncode == 0:
                break
            time.sleep(0.5)
        assert ok.returncode == 0, ok.stdout + ok.stderr
        assert "healthy" in ok.stdout and '"model": "policy-' in ok.stdout
    finally:
        t0 = time.monotonic()
        proc.terminate()
        proc.wait(timeout=10)
        took = time.monotonic() - t0
    assert proc.returncode == 0 and took < 2.0
    assert list((tmp_path / "rec").glob("*.mcap"))
    assert not (tmp_path / "id.json").exists(), "a stopped service leaves no runtime file behind"
    unhealthy = subprocess.run(health, capture_output=True, text=True, env=env)
    assert unhealthy.returncode != 0
