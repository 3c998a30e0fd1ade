"""A newcomer's failures, each ending in one clear line and its documented exit code (README, "When something
fails"), and a failed start leaving no file behind. Replay's own (a missing model or recording, an empty file
in a folder) are in tests/test_replay.py; a payload in neither encoding in tests/test_wire.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from service.solvers.onnx_policy import model_info, shipped_models
from tests.zenoh_helpers import free_port, start_service, stop_service

ROOT = Path(__file__).parents[1]
REGRESSION = ROOT / "recordings" / "regression" / "session.mcap"


def endo_ik(*args: str, timeout: float = 120.0, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``endo-ik ARGS`` as a user runs it (the installed console script of this interpreter's environment)."""
    exe = Path(sys.executable).with_name("endo-ik")
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def one_line(out: subprocess.CompletedProcess, command: str) -> str:
    """The single stderr line of a failed command (no traceback)."""
    assert "Traceback" not in out.stderr, out.stderr
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"endo-ik {command}: "), out.stderr
    return lines[0]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = start_service(tmp_path_factory.mktemp("errors"))
    yield svc
    stop_service(svc)


def test_a_second_service_on_a_port_in_use_says_so_and_leaves_no_file(service, tmp_path):
    folder = tmp_path / "recordings"
    folder.mkdir()
    (folder / "session.mcap").write_bytes(REGRESSION.read_bytes())  # a good file already there
    out = endo_ik("serve", "--listen", f"tcp/127.0.0.1:{service.port}", "--recordings", str(folder))
    assert out.returncode == 2
    line = one_line(out, "serve")
    assert "zenoh: cannot open the session" in line and "the address is in use" in line and ".rs:" not in line
    assert sorted(p.name for p in folder.iterdir()) == ["session.mcap"]  # nothing left behind
    assert endo_ik("replay", "--check", str(folder), "--no-progress").returncode == 0
    fresh = tmp_path / "fresh"
    out = endo_ik("serve", "--listen", f"tcp/127.0.0.1:{service.port}", "--recordings", str(fresh))
    assert out.returncode == 2 and not fresh.exists()  # not even the folder


def test_a_model_that_does_not_fit_the_instrument_says_which_and_why(tmp_path):
    description = json.loads((ROOT / "service" / "data" / "instrument.json").read_text())
    description["tool_length"] = 40.0  # outside the Table I model's family (±25 %) and the shared model's (25 mm)
    (tmp_path / "other.json").write_text(json.dumps(description))
    port = str(free_port())
    cases = [
        (("--instrument", f"left={tmp_path / 'other.json'}"),
         "tool_length = 40 mm is outside the model's range [5.3175, 8.8625] mm"),
        (("--model", f"left={tmp_path / 'missing.onnx'}"), "no such file"),
        (("--model", f"left={ROOT / 'tests' / 'data' / 'fk_golden.json'}"), "onnxruntime cannot load it"),
    ]
    for k, (args, fragment) in enumerate(cases):
        out = endo_ik("serve", "--listen", f"tcp/127.0.0.1:{port}", "--recordings", str(tmp_path / "rec"),
                      "--family-only", *args)
        assert out.returncode == 2, out.stderr
        if k == 0:  # no model serves it: one message, a line per candidate model and why
            assert "Traceback" not in out.stderr and out.stderr.startswith("endo-ik serve: instrument 'left': no "
                                                                           "model serves"), out.stderr
            assert all(f"- {p.name}: " in out.stderr for p in shipped_models()
                       if "pose" in model_info(p).goals), out.stderr
            line = out.stderr
        else:
            line = one_line(out, "serve")
        assert "instrument 'left'" in line and fragment in line, line
    assert not (tmp_path / "rec").exists()


def test_client_exit_codes_and_readable_output(service):
    connect = ("--connect", f"tcp/127.0.0.1:{service.port}")
    far = endo_ik("client", *connect, "--query", "--position", "0", "0", "500")  # outside the workspace: rejected
    assert far.returncode == 1, far.stdout + far.stderr
    result = json.loads(far.stdout.split("result", 1)[1])
    assert result["status"] == "rejected" and "…" in far.stdout and "\\u2026" not in far.stdout
    # beyond the limits but near the workspace: a best effort, not commanded without --allow-approximate
    unreachable = endo_ik("client", *connect, "--query", "--position", "0", "0", "68")
    assert unreachable.returncode == 0, unreachable.stdout + unreachable.stderr
    result = json.loads(unreachable.stdout.split("result", 1)[1])
    assert result["status"] == "unreachable" and not result["commanded"] and "°" in result["message"]
    # --position alone: the orientation is 0 0 1 0 (the straight instrument's tip); reached, exit 0
    reached = endo_ik("client", *connect, "--position", "0", "0", "56.5")
    assert reached.returncode == 0 and '"status": "reached"' in reached.stdout
    nobody = endo_ik("client", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1", "--position", "0", "0",
                     "56.5")
    assert nobody.returncode == 2, nobody.stdout + nobody.stderr
    assert "Traceback" not in nobody.stderr


def test_health_prints_readable_numbers(service):
    out = endo_ik("health", "--connect", f"tcp/127.0.0.1:{service.port}")
    assert out.returncode == 0 and out.stdout.startswith("healthy: "), out.stdout + out.stderr
    status = json.loads(out.stdout.removeprefix("healthy: "))
    for key in ("solve_us_p50", "solve_us_p99"):
        assert round(status[key], 1) == status[key]
