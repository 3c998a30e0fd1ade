"""How fast ``endo-ik replay --check`` (and a replay) reads a long recording: a table of requests per second.

    python scripts/replay_speed.py [--requests 60000] [--replay 2000] [--out results/replay_speed.md]

The recording is made as the service makes it, without the network: the service's own request handler, recorder
and metadata, fed a teleoperation stream (every target a small move along slow sines in joint space, one request
a millisecond of stamps), every request's bytes, start, joint commands and result recorded. ``--check`` then runs
as a user runs it, ``endo-ik replay --check FILE`` in its own process, and so does a replay of the first
``--replay`` requests with the shipped model (re-solving costs a solve each).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from service.core.kinematics import Instrument
from service.edge.app import _metadata
from service.edge.config import InstrumentSettings, RecorderConfig, ServiceConfig
from service.edge.handler import InstrumentState, RequestHandler
from service.edge.recorder import Recorder
from service.edge.wire import Workspace, pack, pose_fields
from service.solvers.policy import PolicySolver


def make_recording(folder: Path, requests: int, seed: int = 7) -> tuple[Path, float]:
    """``requests`` teleoperation targets solved and recorded into one file of ``folder``; (file, seconds)."""
    instrument = Instrument.default()
    solver = PolicySolver.load(instrument=instrument)
    settings = InstrumentSettings(name="left")
    config = ServiceConfig(instruments=(settings,), recorder=RecorderConfig(folder))
    handler = RequestHandler(solver, settings, Workspace.of(instrument))
    state = InstrumentState.home(handler.settings, 0)
    rng = np.random.default_rng(seed)
    mid, half = (instrument.lower + instrument.upper) / 2, (instrument.upper - instrument.lower) / 2
    phases, rates = rng.uniform(0, 2 * np.pi, instrument.dof), rng.uniform(0.05, 0.3, instrument.dof)
    recorder = Recorder(config.recorder, _metadata(config, {"left": solver})).start()
    began = time.perf_counter()
    try:
        for i in range(requests):
            t = i * 1e-3
            q = mid + 0.6 * half * np.sin(2 * np.pi * rates * t + phases)
            payload = pack({"id": i, **pose_fields(instrument.fk(q))})
            outcome = handler.answer(payload, "target", "endo/ik/left/target", i * 1_000_000, state)
            if outcome.commanded_q is not None:
                state = state.with_command(outcome.commanded_q)
            recorder.write("left", "request", payload, i, source="target", log_time_ns=i * 1_000_000)
            for record in outcome.records:
                recorder.write("left", record.kind, record.data, i)
    finally:
        recorder.close()
    assert recorder.path is not None
    return recorder.path, time.perf_counter() - began


def timed(command: list[str]) -> tuple[float, int, str]:
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    lines = done.stdout.strip().splitlines() or done.stderr.strip().splitlines() or [""]
    return time.perf_counter() - t0, done.returncode, lines[-1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=60_000, help="requests in the recording (default 60,000)")
    parser.add_argument("--replay", type=int, default=2_000, help="requests of it to replay (re-solve)")
    parser.add_argument("--out", type=Path, help="also write the table to this Markdown file")
    args = parser.parse_args()
    endo_ik = [sys.executable, "-m", "service.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        path, made_s = make_recording(Path(tmp) / "long", args.requests)
        short, _ = make_recording(Path(tmp) / "short", args.replay)
        size_mib = path.stat().st_size / 2**20
        rows = []
        for what, n, command in (
                ("replay --check", args.requests, [*endo_ik, "replay", "--check", str(path)]),
                ("replay (re-solve, shipped model)", args.replay, [*endo_ik, "replay", str(short)])):
            seconds, code, last = timed(command)
            rows.append(f"| `{what}` | {n:,} | {seconds:.1f} s | {n / seconds:,.0f} | {code} | {last} |")
    table = "\n".join([
        f"Recording: {args.requests:,} teleoperation requests ({size_mib:.1f} MiB, made in {made_s:.0f} s by the "
        "service's handler and recorder). Each command in its own process, start-up included.",
        "",
        "| command | requests | wall time | requests/s | exit | its last line |",
        "|---|---|---|---|---|---|",
        *rows])
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(f"# Replay speed\n\n`python scripts/replay_speed.py`\n\n{table}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
