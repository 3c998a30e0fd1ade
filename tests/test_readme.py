"""The README's commands, and those of the guide's pages in docs/, run as printed against a service started as the
README starts it.

Every command line of the ``sh`` code blocks of the README and the guide (:data:`tests.pages.GUIDE`) is either
run here, with the exit code and the output the page promises (:data:`EXPECTED`), or listed in :data:`SKIPPED`
with why (Docker, training for minutes, a Zenoh router, the suite itself): an explicit list, reviewed with the
pages, and a command in neither makes the test fail. How they run:

- in a working folder of their own (``recordings/regression``, ``tests`` and the other folders the commands
  name are links to the repository's), with the venv's ``bin`` first on the PATH: what ``. .venv/bin/activate``
  does; each through ``bash -c`` as printed;
- against a service started as ``make serve`` starts it (the Makefile's recipe, checked to be
  ``$(BIN)/endo-ik serve``), in that folder, recording to its default ``recordings/``; the one substitution is
  the port: a free one instead of 7447 (``tcp/127.0.0.1:7447`` in a command becomes it, and ``endo-ik
  client``/``health`` without ``--connect`` get ``--connect`` to it), so the test runs beside anything else;
- the stock zenoh-python examples (``z_put.py``, ``z_get.py``; not in this repository) through
  :mod:`tests.zenoh_examples`, the same zenoh-python calls with the same options (``-c``: the local demo's console);
- the README's in-process Python block as a script (its Zenoh client block: ``tests/test_service.py``).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from service.tools.spawn import accepts, client_config, free_port
from tests import zenoh_examples
from tests.pages import GUIDE, guide_text

ROOT = Path(__file__).parents[1]
README = ROOT / "README.md"
VENV_BIN = Path(sys.executable).parent
ACTIVATE = ". .venv/bin/activate"
SERVE = "make serve"

SKIPPED = {
    "make test": "the test suite this test is part of (CI runs it: .ci/run)",
    "make lint": "CI's own step (.ci/run): ruff and mypy over the tree, not a user's command",
    "make eval": "the 10,000-target evaluation, about a minute (the same command as `endo-ik eval` below)",
    "make train": "training from scratch, minutes (tests/test_training.py trains small runs)",
    "git clone --depth 1 https://github.com/eclipse-zenoh/zenoh-python && cd zenoh-python/examples":
        "fetches the stock examples from GitHub; tests/zenoh_examples.py makes their calls",
    "endo-ik eval --solvers policy,gn,dls --targets 10000 --seed 1 --out results/eval":
        "about a minute of measurement (tests/test_evaluate.py runs the protocol on a few targets)",
    "endo-ik bench all --out results/bench": "minutes of measurement (tests/test_bench.py runs it small)",
    "endo-ik bench service --rate 1000 --seconds 60 --recordings /tmp/stream --out results/realtime":
        "two minutes of streaming (tests/test_bench.py streams 2 s at 200 Hz and counts the recorded requests)",
    "endo-ik replay --check /tmp/stream": "needs that stream's recording (tests/test_deadlines.py checks a live one)",
    "endo-ik validate my-instrument.json": "a user's description (tests/test_acceptance.py validates one outside "
                                           "every family, served and refused)",
    "endo-ik validate my-instrument.json --model M.onnx": "a user's description and model (tests/test_acceptance.py)",
    "endo-ik serve --instrument arm=my-instrument.json": "a user's description, a second service in the foreground "
                                                          "(tests/test_acceptance.py serves one measured at start)",
    "python scripts/worker_cost.py": "a measurement, about a minute (docs/performance.md has its figures)",
    "python scripts/soak.py --minutes 30": "thirty minutes (docs/results/soak.md has its output)",
    "endo-ik eval --goal position --solvers policy,gn,lsq,dls --targets 500 --out results/goals":
        "about two minutes of measurement (tests/test_goals.py runs it on 60 targets)",
    "endo-ik eval --goal position_priority --solvers policy,gn,lsq,dls --targets 500 --out results/goals":
        "about two minutes of measurement (tests/test_goals.py measures the peers against the optimum)",
    "endo-ik serve --goal-model left=my_position.onnx":
        "a second service in the foreground, with a model of your own (tests/test_goals.py serves goal models)",
    "endo-ik eval --prefer nearest --solvers policy,gn --instrument my-7-joint-snake.json --targets 300":
        "a user's description, minutes of SLSQP optima (tests/test_prefer.py evaluates a held-out 7-joint chain)",
    "endo-ik bench solvers --prefer nearest --prefer smooth --instrument my-7-joint-snake.json":
        "a user's description, minutes of measurement (tests/test_bench.py runs the solver bench small)",
    "python experiments/prefer_eval.py": "tens of minutes of SLSQP optima over four held-out chains "
                                         "(tests/test_prefer.py runs the same evaluation on one)",
    "python scripts/teleop.py --targets 500 --out results/teleop":
        "minutes of measurement over Zenoh (tests/test_goals.py runs it on 30 master poses)",
    "endo-ik serve --instrument left=left-recalibrated.json":
        "a second service in the foreground (tests/test_instruments.py serves recalibrated descriptions)",
    "endo-ik train --config shipped --instrument service/data/snake6.json --name snake6 --export my_snake6.onnx":
        "training, minutes (the model card has its output; tests/test_training.py trains small runs)",
    "endo-ik serve --instrument left --instrument snake=snake-6dof --model snake=my_snake6.onnx":
        "a second service in the foreground, with the model just trained (tests/test_instruments.py serves both "
        "shipped descriptions, tests/test_training.py solves with a model it trained)",
    "endo-ik train --config shipped --out runs --export service/data/policy.onnx": "training, minutes",
    "endo-ik train --config shared --out runs --export service/data/policy_shared.onnx":
        "training over many structures, about an hour (tests/test_shared.py trains a tiny run and exports it)",
    "endo-ik serve --instrument arm=tests/data/held_out_6.json":
        "a second service in the foreground (tests/test_shared.py serves that description over Zenoh)",
    "endo-ik train --config experiments/configs/paper.json --out runs": "training, minutes",
    "endo-ik train --config shipped --resume": "training, minutes (and an interrupted run to resume)",
    "endo-ik export runs/shipped --out my_policy.onnx": "needs a training run (tests/test_training.py exports one)",
    "docker build -t endo-ik-service .": "Docker or podman: scripts/image_check.py runs the four (make image-check)",
    'docker run --rm --user "$(id -u):$(id -g)" -v "$PWD:/work" -w /work --entrypoint endo-ik endo-ik-service site '
    "init site --host localhost": "Docker or podman: scripts/image_check.py (tests/test_security.py makes sites)",
    'docker run --net=host --user "$(id -u):$(id -g)" -v "$PWD/site/services/service-left:/etc/endo-ik:ro" '
    "endo-ik-service --instrument left": "Docker or podman: scripts/image_check.py",
    'mkdir -p recordings && docker run -p 7447:7447 --user "$(id -u):$(id -g)" -v '
    '"$PWD/site/services/service-left:/etc/endo-ik:ro" -v "$PWD/recordings:/data/recordings" endo-ik-service '
    "--instrument left": "Docker or podman: scripts/image_check.py",
    "endo-ik router --config site/router/router.json5":
        "a router in the foreground on every interface (tests/test_fleet.py runs `endo-ik router` on loopback, with "
        "and without access control)",
    "endo-ik serve --config site/services/service-left/service.json5 --mode client --connect tls/ROUTER:7447 "
    "--instrument left": "needs a Zenoh router at ROUTER and a site (tests/test_fleet.py, tests/test_security.py)",
    "endo-ik serve --config site/services/service-right/service.json5 --mode client --connect tls/ROUTER:7447 "
    "--instrument right": "needs a Zenoh router at ROUTER and a site (tests/test_fleet.py, tests/test_security.py)",
    "endo-ik client --config site/clients/console-right/client.json5 --connect tls/ROUTER:7447 --instrument right "
    "--query --position 0 0 56.5": "needs a Zenoh router at ROUTER (tests/test_fleet.py)",
}

# command as printed → (exit code, fragments its output must hold)
EXPECTED: dict[str, tuple[int, tuple[str, ...]]] = {
    "endo-ik client --position -7.4923 -5.2385 56.8988 --orientation 0.144254039 -0.031966349 -0.988893118 "
    "0.016103584": (0, ('"status": "reached"', '"final": true', '"commanded": true')),
    "endo-ik client --query --position 0 0 56.5": (0, ('"status": "reached"', '"start_source": "last_command"')),
    "endo-ik client --query --position 0 0 56.5 --goal position": (0, ('"goal": "position"', '"status": "reached"')),
    "endo-ik client --query --position 0 0 56.5 --prefer smooth":
        (0, ('"prefer": "smooth"', '"prefer_applied": false', '"status": "reached"')),
    "endo-ik health": (0, ("healthy: ", '"instrument": "left"')),
    "endo-ik replay recordings/regression/session.mcap": (0, ("0 changed", "OK: everything matches")),
    "endo-ik replay recordings/regression/session.mcap --model experiments/models/policy_descent.onnx --json diff.json":
        (1, ("| changed |", "REGRESSION")),
    "endo-ik replay --check recordings/": (0, ("0 problems", "OK: everything matches")),
    "endo-ik model-info service/data/policy.onnx": (0, ("serves the family around 'i2snake-5dof'",
                                                        "lengths ±25%, limits ±25%, θ ±0.02 rad",
                                                        "joints[2].a                  9.2025 … 15.3375 mm")),
    "endo-ik replay --export-foxglove viz.mcap recordings/regression/session.mcap":
        (0, ("wrote viz.mcap", "viewer messages")),
}

LINKED = ("tests", "schemas", "scripts", "config", "docs", "service", "training", "experiments")


def readme_commands() -> list[tuple[str, str]]:
    """``(block tag, command)`` of every line of the ``sh`` blocks of the README, then of the guide's pages, comments
    (``  # …``) cut, lines continued with ``\\`` joined; a command a page repeats (the README's replay lines in
    docs/recordings.md) once, where it first stands."""
    out: list[tuple[str, str]] = []
    for tag, body in re.findall(r"```sh( [\w-]+)?\n(.*?)```", guide_text(), flags=re.S):
        for line in body.replace("\\\n", " ").splitlines():
            command = re.split(r"\s{2,}#", line)[0].strip()
            if command and command not in [c for _, c in out]:
                out.append((tag.strip(), command))
    return out


def test_every_command_is_run_or_skipped_for_a_reason():
    commands = [c for _, c in readme_commands()]
    zenoh_lines = [c for t, c in readme_commands() if t == "zenoh-examples" and c not in SKIPPED]
    handled = set(EXPECTED) | set(SKIPPED) | set(zenoh_lines) | {ACTIVATE, SERVE}
    assert not [c for c in commands if c not in handled], "add to EXPECTED or SKIPPED (with why)"
    assert not [c for c in list(EXPECTED) + list(SKIPPED) if c not in commands], "listed but not in the README"
    assert all(why for why in SKIPPED.values())
    assert {zenoh_examples.split(c)[0] for c in zenoh_lines} == {"z_put", "z_get"}
    # make serve is the service the other commands talk to: what its recipe runs
    makefile = (ROOT / "Makefile").read_text()
    recipe = re.search(r"^serve: .*\n\t(.*)$", makefile, flags=re.M)
    assert recipe and recipe.group(1).strip() == "$(BIN)/endo-ik serve", "the README test starts what make serve does"
    assert "BIN := $(VENV)/bin" in makefile and "VENV ?= .venv" in makefile


def _workdir(tmp: Path) -> Path:
    work = tmp / "work"
    (work / "recordings").mkdir(parents=True)
    (work / "recordings" / "regression").symlink_to(ROOT / "recordings" / "regression")
    for name in LINKED:
        (work / name).symlink_to(ROOT / name)
    return work


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("ENDO_IK_RECORDINGS", "ZENOH_CONFIG", "VIRTUAL_ENV")}
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"  # what `. .venv/bin/activate` does
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _serve(work: Path, port: int, log: Path) -> subprocess.Popen:
    """``endo-ik serve`` as make serve runs it, on ``port``; returns once its status answers."""
    with log.open("w") as out:
        proc = subprocess.Popen(["endo-ik", "serve", "--listen", f"tcp/127.0.0.1:{port}"], cwd=work, env=_env(),
                                stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while not accepts(port):
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)
    with zenoh.open(client_config(port)) as session:
        while not any(r.ok is not None for r in session.get("endo/ik/left/status", timeout=1.0)):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
    return proc


def _on_port(command: str, port: int) -> str:
    """The one substitution: the service's port (and, where no shell runs, what ``$(endo-ik site client USER)``
    prints: the local demo's path)."""
    from service.edge.site import existing_local_site

    command = command.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    site = existing_local_site()
    if site is not None:
        command = re.sub(r'"\$\(endo-ik site client (\w+)\)"', lambda m: str(site.client_config(m.group(1))), command)
    words = shlex.split(command)
    if words[:2] in (["endo-ik", "client"], ["endo-ik", "health"]) and "--connect" not in words:
        command += f" --connect tcp/127.0.0.1:{port}"
    return command


@pytest.mark.timeout(240)
def test_the_readmes_commands_run_as_printed(tmp_path):
    work = _workdir(tmp_path)
    port = free_port()
    proc = _serve(work, port, tmp_path / "serve.log")
    ran = []
    outputs: dict[str, str] = {}
    try:
        with ExitStack():
            for tag, command in readme_commands():
                if command in SKIPPED or command in (ACTIVATE, SERVE):
                    continue
                if tag == "zenoh-examples":
                    lines = zenoh_examples.run(_on_port(command, port))
                    _check_example(command, lines)
                    outputs[command] = "\n".join(lines)
                    ran.append(command)
                    continue
                code, fragments = EXPECTED[command]
                out = subprocess.run(["bash", "-c", _on_port(command, port)], cwd=work, env=_env(),
                                     capture_output=True, text=True, timeout=120)
                text = out.stdout + out.stderr
                assert out.returncode == code, f"{command}: exit {out.returncode}, expected {code}\n{text[-3000:]}"
                missing = [f for f in fragments if f not in text]
                assert not missing, f"{command}: {missing} not in\n{text[-3000:]}"
                assert "Traceback" not in text, f"{command}\n{text[-3000:]}"
                outputs[command] = out.stdout
                ran.append(command)
    finally:
        proc.terminate()
        proc.wait(timeout=15)
    assert proc.returncode == 0, (tmp_path / "serve.log").read_text()
    assert set(EXPECTED) <= set(ran)
    _check_samples(outputs)
    assert (work / "diff.json").exists() and (work / "viz.mcap").exists()
    assert list((work / "recordings").glob("endo-ik_*.mcap")), "the service recorded to recordings/ as the README says"


FIRST_CLIENT = next(c for c in EXPECTED if c.startswith("endo-ik client --position"))
VOLATILE = ("id", "stamp_ns", "solve_time_us", "solve_us_p50", "solve_us_p99", "busy_us_p50", "busy_us_p99",
            "busy_us_max")  # differ from run to run


def first_solve_sample(stdout: str) -> str:
    """What the README shows of the first ``endo-ik client`` run: its first and last joint commands (each up to
    ``final``), then the result as printed."""
    joints = [line for line in stdout.splitlines() if line.startswith("joints ")]
    shown = [joints[0], "…", joints[-1]] if len(joints) > 2 else joints

    def cut(line: str) -> str:
        command = json.loads(line.removeprefix("joints "))
        head = {k: command[k] for k in ("id", "step", "q", "final")}
        return "joints " + json.dumps(head, ensure_ascii=False)[:-1] + ", …}"

    result = stdout[stdout.index("result {"):].rstrip()
    return "\n".join(line if line == "…" else cut(line) for line in shown) + "\n" + result


def _masked(text: str) -> str:
    """``text`` with what differs from run to run masked, and every number to 6 significant digits."""
    for key in VOLATILE:
        text = re.sub(rf'("{key}":\s*)("[^"]*"|-?[\d.e+-]+)', r"\1<…>", text)
    return re.sub(r"-?\d+\.\d+(?:e[+-]?\d+)?|-?\d+e[+-]?\d+", lambda m: f"{float(m.group()):.6g}", text)


def _check_samples(outputs: dict[str, str]) -> None:
    """The README's sample outputs are this run's: the first solve's whole block, and every value the stock
    examples' transcript shows (its replies are cut with ``…``). With ``README_SAMPLES=write`` in the
    environment the first block is rewritten from this run instead (then read the diff)."""
    text = README.read_text()
    block = re.search(r"then the result:\n\n```text\n(.*?)\n```", text, flags=re.S)
    assert block, "the README shows the first solve's output after 'then the result:'"
    fresh = first_solve_sample(outputs[FIRST_CLIENT])
    if os.environ.get("README_SAMPLES") == "write":
        README.write_text(text.replace(block.group(1), fresh))
    else:
        assert _masked(block.group(1)) == _masked(fresh), f"the README's first solve is stale; this run's:\n{fresh}"
    text = README.read_text()
    transcript = re.search(r"What they print.*?```text\n(.*?)```", text, flags=re.S)
    assert transcript
    fresh_transcript = transcript.group(1)
    for line in re.findall(r"^>> Received \('[\w/]+': '\{.*\}'\)$", transcript.group(1), flags=re.M):
        key = line.split("'")[1]
        reply = next(o.splitlines()[-1] for c, o in outputs.items() if f"-s {key}" in c or f"-s '{key}" in c)
        fresh_line = _abridged(reply)
        if os.environ.get("README_SAMPLES") == "write":
            fresh_transcript = fresh_transcript.replace(line, fresh_line)
        else:
            assert _masked(line) == _masked(fresh_line), f"the README's {key} reply is stale; this run's:\n{fresh_line}"
    if os.environ.get("README_SAMPLES") == "write":
        README.write_text(text.replace(transcript.group(1), fresh_transcript))


def _abridged(line: str) -> str:
    """A stock example's reply line as the README shows it: a solve's ``q_start`` and a status's ``recording``
    cut after their first entries (``…``), the rest as printed."""
    head, body = line.split("': '", 1)
    reply = json.loads(body.removesuffix("')"))
    parts = []
    for name, value in reply.items():
        if name == "q_start":
            parts.append(f'"{name}":[{json.dumps(value[0])},…]')
        elif name == "recording":
            shown = ",".join(f'"{k}":{json.dumps(v, separators=(",", ":"))}' for k, v in list(value.items())[:2])
            parts.append(f'"{name}":{{{shown},…}}')
        else:
            parts.append(f'"{name}":{json.dumps(value, separators=(",", ":"), ensure_ascii=False)}')
    return f"{head}': '{{{','.join(parts)}}}')"


def _check_example(command: str, lines: list[str]) -> None:
    """What the README says each stock example prints."""
    if "z_put.py" in command:
        assert lines[-1].startswith("Putting Data ('endo/ik/left/target'"), lines
        return
    last = lines[-1]
    if " -p hello" in command:
        assert last.startswith(">> Received (ERROR: ") and "not valid JSON" in last and "the service accepts" in last
        return
    assert last.startswith(">> Received ('"), lines
    body = json.loads(last.split("': '", 1)[1].removesuffix("')"))
    if "status" in command:
        assert body["instrument"] == "left" and body["recording"]["ok"] is True
    else:
        assert body["status"] == "reached" and body["id"] == "z-get-1"


def test_the_guides_in_process_python_runs(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", guide_text(), flags=re.S)
    block = next(b for b in blocks if "PolicySolver.load()" in b)
    out = subprocess.run([sys.executable, "-c", block], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("reached ")


def test_the_guides_recalibration_example_is_served_by_the_shipped_model(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", guide_text(), flags=re.S)
    block = next(b for b in blocks if "Instrument.from_file" in b)
    out = subprocess.run([sys.executable, "-c", block], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    from service.solvers.onnx_policy import model_info, shipped_model_path

    assert out.stdout.split() == ["reached", model_info(shipped_model_path()).model_id, "left-recalibrated"]
    assert (tmp_path / "left-recalibrated.json").is_file()


def test_make_serve_installs_what_the_service_needs_and_make_test_what_the_tests_need():
    """`make serve`: the project and its core dependencies (no extra, so no torch); `make test`: the extras the
    tests need (torch, pinned) and Ajv; one venv, a stamp per use, a lock between them (scripts/setup_venv.py)."""
    import tomllib

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import setup_venv
    finally:
        sys.path.pop(0)
    # each under its lock: the exact versions CI and a fresh clone both get (tests/test_lock.py keeps them current)
    assert setup_venv.INSTALLS["service"] == ["-e", ".", "-c", "requirements/service.txt"]
    assert setup_venv.INSTALLS["test"] == ["-e", ".[train,test]", "-c", "requirements/test.txt"]
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not [d for d in project["dependencies"] if d.startswith("torch")]
    assert "torch==2.13.0" in project["optional-dependencies"]["train"]
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^serve: setup-service$", makefile, flags=re.M)
    assert re.search(r"^test: setup-test$", makefile, flags=re.M)
    assert "scripts/setup_venv.py $(VENV) service" in makefile and "scripts/setup_venv.py $(VENV) test" in makefile
    lock = json.loads((ROOT / "scripts" / "ajv" / "package-lock.json").read_text())
    assert {"ajv", "ajv-formats"} <= {p.removeprefix("node_modules/") for p in lock["packages"]}


def test_what_the_service_records_by_default_is_ignored_by_git():
    ignored = (ROOT / ".gitignore").read_text().splitlines()
    assert "/recordings/*.mcap" in ignored and "/recordings/*.mcap.*" in ignored  # not recordings/regression/
    assert "/scripts/ajv/node_modules/" in ignored and "/.venv.lock" in ignored


def test_nothing_points_outside_the_repository():
    """The model's statement is docs/kinematics.md: no file names a folder outside the repository."""
    outside = "shared" + "/"
    found = []
    for folder in ("service", "training", "schemas", "scripts", "tests", "docs", "config"):
        for path in (ROOT / folder).rglob("*"):
            if "node_modules" in path.parts or "__pycache__" in path.parts or not path.is_file():
                continue
            if path.suffix in (".py", ".md", ".json", ".json5", ".txt", ".mjs", ".toml", ".cfg"):
                if outside in path.read_text(errors="replace"):
                    found.append(str(path.relative_to(ROOT)))
    for folder in ("experiments",):
        for path in (ROOT / folder).rglob("*"):
            if path.is_file() and path.suffix in (".py", ".md", ".json") and outside in path.read_text():
                found.append(str(path.relative_to(ROOT)))
    for name in ("README.md", "Makefile", "Dockerfile", "pyproject.toml"):
        if outside in (ROOT / name).read_text():
            found.append(name)
    assert not found


def test_the_readme_speaks_to_users():
    """Dated, machine-specific figures live in docs/performance.md; the README links it."""
    text = README.read_text()
    for phrase in ("this machine", "shared VM", "sessions' runs", "on this AVX"):
        assert phrase not in text, phrase
    assert "(docs/performance.md)" in text and (ROOT / "docs" / "performance.md").exists()
    headings = re.findall(r"^## (.+)$", text, flags=re.M)
    order = [next(i for i, h in enumerate(headings) if h.startswith(name)) for name in
             ("Setup", "The first solve", "Any Zenoh client", "The service", "Recordings", "When something fails",
              "Instruments", "Deployment", "What the service guarantees", "Where to read more")]
    assert order == sorted(order), headings


def test_the_readme_fits_on_a_few_screens_and_links_every_page_of_the_guide():
    """What a user needs first, about 2,500 words at most; the rest in docs/ by subject, each page linked, and one
    "where things are" (docs/architecture.md), not two."""
    text = README.read_text()
    assert len(text.split()) <= 2600, len(text.split())
    assert all(f"(docs/{page.name})" in text for page in GUIDE[1:]), [p.name for p in GUIDE[1:]
                                                                       if f"(docs/{p.name})" not in text]
    architecture = (ROOT / "docs" / "architecture.md").read_text()
    assert "## Where things are" not in text and "## Where things are" in architecture


def _table(path: Path) -> dict[str, dict[str, str]]:
    """A results file's first Markdown table: row label → column header → cell."""
    lines = [line for line in path.read_text().splitlines() if line.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = dict(zip(header[1:], cells[1:], strict=True))
    return rows


def test_the_figures_the_guide_quotes_are_those_of_docs_results():
    """The prose's figures of the goals and teleoperation are read from the results they come from (they were
    copied by hand and went stale: "94 % … not commanded" where the results said 0.2 % commanded)."""
    text = " ".join(guide_text().split())
    teleop = _table(ROOT / "docs" / "results" / "teleop" / "teleop.md")
    position = _table(ROOT / "docs" / "results" / "goals" / "eval_position.md")
    priority = _table(ROOT / "docs" / "results" / "goals" / "eval_position_priority.md")
    ratio = teleop["orientation / optimum, ratio of medians"]["position priority"]
    not_commanded = 100 - float(teleop["commanded (%)"]["pose (default)"])
    pose_median = float(teleop["position error mm, median"]["pose (default)"])
    quoted = [f"the orientation {ratio}× the optimum at that position",
              f"(median {pose_median:.2g} mm, {not_commanded:.1f} % of the answers unreachable and not commanded)",
              f"a median joint motion {position['policy']['ratio of medians']}× the least there is",
              f"the orientation {priority['policy']['ratio of medians']}× the best there is at that position",
              f"(per target: median {priority['policy']['per target median / p90'].replace(' / ', '×, p90 ')}×)"]
    missing = [q for q in quoted if q not in text]
    assert not missing, missing
