"""A/B of the service at a haptic master's rate: the same 1 kHz stream from one client to the service of another
tree (a checkout of an earlier commit) and this one's, alternated round by round, beside the bare echo.

    git worktree add /tmp/before <commit>
    .venv/bin/python experiments/stream_ab.py /tmp/before [ROUNDS] [SECONDS]

Each round: the echo (half the stream), then both services in turn (the order alternates), each started fresh from
its own tree (``python -m service.cli serve``, recording). Printed: each round's p50, p99.9, share unanswered and the
CPU per target outside Zenoh's threads; then the medians over rounds and the median of the after/before ratios.
On a shared 2-core machine a run's speed drifts by up to 2× within minutes: the ratios of alternated rounds are the
figure, not one run's microseconds.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from service.core.kinematics import Instrument
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.zenoh_config import client_config
from service.tools import spawn as harness
from service.tools import stream as st

KEY = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"
KEYS = ["p50", "p99", "p99.9", "max", "unanswered_pct", "cpu_us_per_target", "cpu_us_per_target_zenoh",
        "cpu_us_per_target_service"]


def serve(tree: str) -> tuple[subprocess.Popen, int]:
    """``endo-ik serve`` of ``tree`` on a free loopback port, recording to a temporary folder; ready when it returns."""
    port = harness.free_port()
    command = [sys.executable, "-m", "service.cli", "serve", "--listen", harness.loopback(port), "--recordings",
               tempfile.mkdtemp(), "--log-level", "warning"]
    proc = subprocess.Popen(command, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "PYTHONPATH": tree})
    while not harness.accepts(port):
        time.sleep(0.05)
    with zenoh.open(harness.client_config(port, "monitor")) as session:
        while not any(r.ok is not None for r in session.get(f"{KEY}/status", timeout=1.0)):
            time.sleep(0.1)
    return proc, port


def main() -> int:
    before_tree = sys.argv[1]
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    seconds = float(sys.argv[3]) if len(sys.argv) > 3 else 10.0
    trees = {"before": before_tree, "after": str(Path(__file__).resolve().parents[1])}
    inst = Instrument.default()
    payloads = st.target_payloads(inst, st.smooth_path(inst, int(1000 * seconds), 1000.0))
    rows: dict[str, list[dict[str, Any]]] = {"echo": [], "before": [], "after": []}
    for r in range(rounds):
        echo = st.start_echo(harness.free_port())
        try:
            with zenoh.open(client_config(echo.endpoint)) as session:
                rows["echo"].append(st.stream(session, st.ECHO_IN, st.ECHO_OUT, payloads[: len(payloads) // 2],
                                              1000.0, pid=echo.proc.pid).summary())
        finally:
            echo.stop()
        for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
            proc, port = serve(trees[name])
            try:
                with zenoh.open(harness.client_config(port)) as session:
                    rows[name].append(st.stream(session, f"{KEY}/target", f"{KEY}/result", payloads, 1000.0,
                                                pid=proc.pid).summary())
            finally:
                proc.terminate()
                proc.wait()
        last = {n: v[-1] for n, v in rows.items()}
        print(f"round {r}: " + "; ".join(
            f"{n} p50 {x['p50']:.0f} µs, p99.9 {x['p99.9']:.0f} µs, unanswered {x['unanswered_pct']:.2f} %, "
            f"CPU outside Zenoh {x.get('cpu_us_per_target_service', float('nan')):.0f} µs" for n, x in last.items()),
              flush=True)
    print("\n| | " + " | ".join(KEYS) + " |\n|---|" + "---|" * len(KEYS))
    for name, values in rows.items():
        cells = " | ".join(f"{np.median([x.get(k, np.nan) for x in values]):.1f}" for k in KEYS)
        print(f"| {name} (median of {len(values)}) | {cells} |")
    print()
    for k in KEYS:
        after = np.array([x.get(k, np.nan) for x in rows["after"]])
        before = np.array([x.get(k, np.nan) for x in rows["before"]])
        print(f"after/before {k}: median of the rounds' ratios {np.median(after / before):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
