"""Build the `endo-ik-service` image and run it as the README says, checked from outside; prints what it measured.

No Docker engine and no registry are needed: podman builds and runs the image (as root), on a Debian
base that mmdebstrap makes from this machine's own apt sources. The README's Docker commands (the
```` ```sh docker ```` block) are run as printed with ``docker`` → ``podman``, a free host port for
7447 and a fresh recordings folder owned by a non-root user (uid 4242) for ``$PWD/recordings``.

What it checks, in order: the build (time, size); the image's default command without a site (refused, one
line); a site made by the image (``endo-ik site init``, private files); the bridge run with the site's service
identity mounted (ready time; from the host, a client per role: the console's reachable target solved and its bad
payload rejected, the robot's joint state the next start, the monitor's status answered and its forged joint
command dropped, an anonymous session and one without a certificate refused; the image's own HEALTHCHECK);
SIGTERM (exit 0 within the stop timeout, the recording finished, private); the host-network run (healthy on its
own service, and not fooled by another service on the same host); the recording replayed and ``--check``-ed by the
image under another uid. Exit 0 when every check holds.

    python scripts/image_check.py --install   # apt-get the tools first when missing (root)

Podman's configuration for this run lives in a folder of its own (``--work``): the ``runc`` runtime
(crun refuses this machine's hybrid cgroup layout), container ulimits at or below the host's, overlay
storage, ``--format docker`` (the OCI format drops the HEALTHCHECK), and the host's CA bundle mounted
read-only into the build so that pip trusts the network's TLS proxy.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.edge.mcap_files import is_finished  # noqa: E402
from service.edge.wire import ENCODING  # noqa: E402
from service.edge.zenoh_config import client_config, zenoh_config  # noqa: E402
from service.tools.spawn import free_port  # noqa: E402

TOOLS = {"podman": "podman", "buildah": "buildah", "mmdebstrap": "mmdebstrap", "runc": "runc", "newuidmap": "uidmap"}
BASE = "localhost/endo-ik-base:bookworm"
IMAGE = "endo-ik-service"
CA_BUNDLE = Path("/etc/ssl/certs/ca-certificates.crt")
APT_SOURCES = Path("/etc/apt/sources.list.d/debian.sources")
HOST_UID = "4242:4242"  # the owner of the host's recordings folder, as a user's folder would be
REPLAY_UID = "4343:4343"  # yet another uid replays what the service left
CONTAINERS_CONF = """\
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]
[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
"""
STORAGE_CONF = """\
[storage]
driver = "overlay"
runroot = "/run/containers/storage"
graphroot = "/var/lib/containers/storage"
"""
REACHABLE = ["--position", "-7.4923", "-5.2385", "56.8988",
             "--orientation", "0.144254039", "-0.031966349", "-0.988893118", "0.016103584"]


class Check:
    """The rows of the report; a failed check is kept and the run goes on to clean up."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, bool, str]] = []

    def __call__(self, what: str, ok: bool, detail: str = "") -> bool:
        self.rows.append((what, ok, detail))
        print(f"{'ok  ' if ok else 'FAIL'} {what}: {detail}", flush=True)
        return ok

    def table(self) -> str:
        lines = ["| check | result | measured |", "|---|---|---|"]
        lines += [f"| {w} | {'ok' if ok else 'FAIL'} | {d} |" for w, ok, d in self.rows]
        return "\n".join(lines)


def run(cmd: list[str], env: dict[str, str], check: bool = True, timeout: float = 900,
        **kw: object) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, **kw)
    if check and done.returncode != 0:
        raise RuntimeError(f"{shlex.join(cmd)} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done


def install_tools(allowed: bool) -> None:
    missing = sorted({pkg for tool, pkg in TOOLS.items() if shutil.which(tool) is None})
    if not missing:
        return
    if not allowed:
        raise SystemExit(f"image_check: missing {', '.join(missing)}: install them (apt-get) or pass --install")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    subprocess.run(["apt-get", "update", "-q"], check=True, env=env, stdout=subprocess.DEVNULL)
    subprocess.run(["apt-get", "install", "-y", "-q", *missing], check=True, env=env, stdout=subprocess.DEVNULL)


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```sh docker\n(.*?)```", text, flags=re.S)
    if not block:
        raise SystemExit("image_check: the README has no ```sh docker block")
    return [line.split("  #")[0].strip() for line in block.group(1).splitlines() if line.strip()]


def podman_env(work: Path) -> dict[str, str]:
    (work / "containers.conf").write_text(CONTAINERS_CONF)
    (work / "storage.conf").write_text(STORAGE_CONF)
    return {**os.environ, "CONTAINERS_CONF": str(work / "containers.conf"),
            "CONTAINERS_STORAGE_CONF": str(work / "storage.conf")}


def make_base(env: dict[str, str], work: Path, check: Check, rebuild: bool) -> None:
    if not rebuild and run(["podman", "image", "exists", BASE], env, check=False).returncode == 0:
        check("base image", True, f"{BASE} (made earlier by mmdebstrap; --rebuild-base to remake it)")
        return
    began = time.monotonic()
    tar = work / "base.tar"
    run(["mmdebstrap", "--variant=minbase", "--include=python3,python3-venv,ca-certificates", "bookworm",
         str(tar), str(APT_SOURCES)], env, timeout=1200)
    run(["podman", "import", str(tar), BASE], env)
    tar.unlink()
    check("base image", True, f"{BASE} by mmdebstrap --variant=minbase in {time.monotonic() - began:.0f} s")


def podman_args(command: str, port: int, folder: Path, name: str | None, work: Path) -> list[str]:
    """A README ``docker run`` line as podman arguments, detached and named (``name`` ``None``: in the foreground,
    removed after), host port, user and folders substituted (``$PWD`` is ``work``)."""
    command = command.split("&&")[-1].strip()
    command = command.replace("7447:7447", f"{port}:7447").replace('"$(id -u):$(id -g)"', HOST_UID)
    command = command.replace('"$PWD/recordings:/data/recordings"', f"{folder}:/data/recordings")
    command = command.replace('"$PWD', f'"{work}')
    args = shlex.split(command)
    assert args[:2] == ["docker", "run"], command
    return ["podman", "run", "-d", "--name", name, *args[2:]] if name else ["podman", "run", *args[2:]]


def wait_ready(env: dict[str, str], endpoint: str, config: Path | None, container: str | None = None,
               timeout: float = 60.0) -> None:
    """Return once a service answers ``endo-ik health`` on ``endpoint`` (as the user of client ``config``); fail
    early if ``container`` stopped."""
    began = time.monotonic()
    while time.monotonic() - began < timeout:
        done = run([sys.executable, "-m", "service.cli", "health", "--connect", endpoint, "--timeout", "1",
                    *(["--config", str(config)] if config else [])], env, check=False)
        if done.returncode == 0:
            return
        if container is not None:
            state = run(["podman", "inspect", container, "--format", "{{.State.Status}}"], env,
                        check=False).stdout.strip()
            if state not in ("running", "created", "configured"):
                logs = run(["podman", "logs", container], env, check=False)
                raise RuntimeError(f"{container} is {state}:\n{logs.stdout[-3000:]}{logs.stderr[-3000:]}")
        time.sleep(0.25)
    raise RuntimeError(f"no healthy service on {endpoint} within {timeout} s")


def site_client(site: Path, user: str, endpoint: str) -> zenoh.Config:
    """A user's client configuration of the site, on ``endpoint`` (its files read beside it)."""
    config = zenoh_config("client", connect=(endpoint,), config_file=site / "clients" / user / "client.json5")
    return config


def roles(env: dict[str, str], site: Path, port: int, check: Check, where: str) -> None:
    """From the host, a client per role of the site against the container's service on ``port``."""
    endpoint = f"tls/localhost:{port}"
    console = site / "clients" / "console-left" / "client.json5"
    put = run([sys.executable, "-m", "service.cli", "client", "--config", str(console), "--connect", endpoint,
               *REACHABLE], env, check=False)
    found = re.search(r"^result (\{.*\})", put.stdout, flags=re.S | re.M)
    solved = json.loads(found.group(1))["status"] if found else f"no result (exit {put.returncode}) {put.stderr}"
    check(f"{where}: console's reachable target", solved == "reached", f"`endo-ik client --config …`: {solved}")
    with zenoh.open(site_client(site, "console-left", endpoint)) as session:
        replies = list(session.get("endo/ik/left/solve", payload=b"hello", encoding=ENCODING, timeout=5.0))
    bad = "no reply"
    if replies and replies[0].err is not None:
        body = msgpack.unpackb(replies[0].err.payload.to_bytes())
        bad = f"{body['status']}: {body['message']}"
    check(f"{where}: console's bad payload", bad.startswith("rejected"), bad[:160])
    q = [5.0, 0.0, 0.0, 0.0, 0.0]
    with zenoh.open(site_client(site, "robot-left", endpoint)) as robot:
        robot.put("endo/ik/left/joint_state", msgpack.packb({"q": q}))
        time.sleep(0.5)
    with zenoh.open(site_client(site, "console-left", endpoint)) as session:
        replies = list(session.get("endo/ik/left/solve", payload=msgpack.packb(
            {"id": "after-robot", "position": [0.0, 0.0, 51.5], "orientation": [0.0, 0.0, 1.0, 0.0]}), timeout=5.0))
        start = msgpack.unpackb(replies[0].ok.payload.to_bytes())["start_source"] if replies and replies[0].ok \
            else "no reply"
    check(f"{where}: robot's joint state", start == "joint_state", f"the next solve starts from {start}")
    with zenoh.open(site_client(site, "monitor", endpoint)) as monitor, \
            zenoh.open(site_client(site, "robot-left", endpoint)) as robot:
        got: list[bytes] = []
        robot.declare_subscriber("endo/ik/left/joints", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        replies = list(monitor.get("endo/ik/left/status", timeout=5.0))
        status = msgpack.unpackb(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else {}
        monitor.put("endo/ik/left/joints", msgpack.packb({"id": "forged", "step": 0, "q": q, "final": True,
                                                          "stamp_ns": 0}))
        time.sleep(0.5)
    forged = any(b"forged" in g for g in got)
    check(f"{where}: monitor", status.get("instrument") == "left" and not forged,
          f"status answered ({status.get('requests')} requests); its forged joint command "
          f"{'REACHED the robot' if forged else 'never reached the robot'}")
    refused = []
    for what, config in (("anonymous", client_config(f"tcp/127.0.0.1:{port}")),
                         ("no certificate", zenoh_config("client", connect=(endpoint,)))):
        try:
            zenoh.open(config).close()
        except zenoh.ZError:
            refused.append(what)
    check(f"{where}: sessions without a certificate", refused == ["anonymous", "no certificate"],
          f"refused: {', '.join(refused) or 'none'}")


def stop(env: dict[str, str], name: str) -> tuple[int, float]:
    began = time.monotonic()
    run(["podman", "stop", "-t", "10", name], env)
    took = time.monotonic() - began
    code = int(run(["podman", "inspect", name, "--format", "{{.State.ExitCode}}"], env).stdout.strip())
    return code, took


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--install", action="store_true", help="apt-get install podman and mmdebstrap when missing")
    parser.add_argument("--rebuild-base", action="store_true", help="make the Debian base again")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = parser.parse_args(argv)
    if os.geteuid() != 0:
        raise SystemExit("image_check: run as root (podman builds and runs the image as root here)")
    install_tools(args.install)
    work = args.work or Path(tempfile.mkdtemp(prefix="endo-ik-image-"))
    work.mkdir(parents=True, exist_ok=True)
    env = podman_env(work)
    check = Check()
    build, init, host_net, bridge = readme_commands()
    names = ("endo-ik-check-bridge", "endo-ik-check-host")
    impostor = None
    try:
        for name in names:
            run(["podman", "rm", "-f", name], env, check=False)
        make_base(env, work, check, args.rebuild_base)
        began = time.monotonic()
        cmd = [*shlex.split(build.replace("docker build", "podman build --format docker", 1))]
        cmd[-1:-1] = ["--build-arg", f"BASE_IMAGE={BASE}"]
        if CA_BUNDLE.exists():
            cmd[-1:-1] = ["-v", f"{CA_BUNDLE}:{CA_BUNDLE}:ro"]
        run(cmd, env, cwd=ROOT, timeout=1800)
        size = run(["podman", "image", "inspect", IMAGE, "--format", "{{.Size}}"], env).stdout.strip()
        check("build", True, f"`{build}` in {time.monotonic() - began:.0f} s, {int(size) / 1e6:.0f} MB")
        health = json.loads(run(["podman", "image", "inspect", IMAGE, "--format", "{{json .Config.Healthcheck}}"],
                                env).stdout or "null")
        check("image HEALTHCHECK", bool(health) and "--self" in " ".join(health.get("Test", [])),
              " ".join(health.get("Test", [])) if health else "none (built in OCI format?)")

        # the default command with no site mounted: refused, saying what to mount
        bare = run(["podman", "run", "--rm", IMAGE], env, check=False)
        check("no site: refused", bare.returncode == 2 and "/etc/endo-ik" in bare.stderr,
              f"exit {bare.returncode}: {bare.stderr.strip()[-220:]}")

        # a site, made by the image as the README says, in a folder of a non-root user
        os.chown(work, *(int(v) for v in HOST_UID.split(":")))
        made = run(podman_args(init, 0, work, None, work), env, check=False)
        site = work / "site"
        modes = {oct(p.stat().st_mode & 0o777) for p in site.rglob("*")} if site.exists() else set()
        check("site init", made.returncode == 0 and modes == {"0o700", "0o600"},
              f"exit {made.returncode}: {len(list(site.rglob('*.json5')))} configurations, modes {sorted(modes)}")
        host_view = work / "host-site"  # the same files, readable by this (root) process for the host's clients
        shutil.copytree(site, host_view)

        # through the bridge, a published port and a fresh folder of a non-root user
        port = free_port()
        folder = work / "recordings"
        folder.mkdir()
        os.chown(folder, *(int(v) for v in HOST_UID.split(":")))
        began = time.monotonic()
        run(podman_args(bridge, port, folder, names[0], work), env)
        monitor = host_view / "clients" / "monitor" / "client.json5"
        wait_ready(env, f"tls/localhost:{port}", monitor, names[0])
        check("bridge: ready", True, f"{time.monotonic() - began:.1f} s from `podman run` to a healthy answer "
              f"on localhost:{port} (mutual TLS)")
        roles(env, host_view, port, check, "bridge")
        hc = run(["podman", "healthcheck", "run", names[0]], env, check=False)
        check("bridge: the image's HEALTHCHECK", hc.returncode == 0, f"podman healthcheck run: exit {hc.returncode}")
        code, took = stop(env, names[0])
        check("bridge: SIGTERM", code == 0 and took < 10, f"exit {code} in {took:.1f} s")
        files = sorted(folder.glob("*.mcap"))
        owners = {f"{f.stat().st_uid}:{f.stat().st_gid}" for f in files}
        private = all(f.stat().st_mode & 0o077 == 0 for f in files)
        check("bridge: recording", bool(files) and all(is_finished(f) for f in files) and owners == {HOST_UID}
              and private, f"{[f.name for f in files]}, finished, owned by {', '.join(sorted(owners))}, "
              f"{'private (0600)' if private else 'readable by others'}")

        # the host network; another service on this host must not answer the container's health check
        impostor_port = free_port()
        impostor = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--listen",
                                     f"tcp/127.0.0.1:{impostor_port}", "--recordings", str(work / "impostor")],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        wait_ready(env, f"tcp/127.0.0.1:{impostor_port}", None)
        began = time.monotonic()
        run(podman_args(host_net, 0, folder, names[1], work), env)
        wait_ready(env, "tls/localhost:7447", monitor, names[1])
        check("host network: ready", True, f"{time.monotonic() - began:.1f} s on tls/localhost:7447")
        hc = run(["podman", "healthcheck", "run", names[1]], env, check=False)
        check("host network: HEALTHCHECK", hc.returncode == 0, f"exit {hc.returncode}")
        fooled = run(["podman", "exec", names[1], "endo-ik", "health", "--self", "--timeout", "2", "--config",
                      "/etc/endo-ik/client.json5", "--connect", f"tcp/127.0.0.1:{impostor_port}"], env, check=False)
        check("host network: another service's answer does not count", fooled.returncode == 1,
              fooled.stdout.strip().splitlines()[-1] if fooled.stdout.strip() else f"exit {fooled.returncode}")
        code, took = stop(env, names[1])
        check("host network: SIGTERM", code == 0, f"exit {code} in {took:.1f} s")

        # what the service left, replayed by the image under the recordings' owner (they are private: 0600)
        mount = f"{folder}:/data/recordings:ro"
        for what, extra in (("replay --check", ["--check"]), ("replay", [])):
            done = run(["podman", "run", "--rm", "--user", HOST_UID, "-v", mount, "--entrypoint", "endo-ik", IMAGE,
                        "replay", *extra, "--no-progress", "/data/recordings"], env, check=False)
            last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr.strip()[-300:]
            check(f"{what} by the image, uid {HOST_UID}", done.returncode == 0, f"exit {done.returncode}: {last}")
        other = run(["podman", "run", "--rm", "--user", REPLAY_UID, "-v", mount, "--entrypoint", "endo-ik", IMAGE,
                     "replay", "--check", "--no-progress", "/data/recordings"], env, check=False)
        check(f"another uid ({REPLAY_UID}) cannot read them", other.returncode != 0, f"exit {other.returncode}")
    except Exception as err:  # a step that could not run is a failed check; clean up all the same
        check("run", False, str(err).replace("\n", " ")[:2000])
    finally:
        if impostor is not None:
            impostor.terminate()
            impostor.wait(timeout=10)
        for name in names:
            run(["podman", "rm", "-f", name], env, check=False)
    print()
    print(check.table())
    return 0 if all(ok for _, ok, _ in check.rows) else 1


if __name__ == "__main__":
    sys.exit(main())
