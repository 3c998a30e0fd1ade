"""The target worker's own time per target inside a 1 kHz stream, for this tree and others, alternated.

    git worktree add /tmp/before <commit>
    .venv/bin/python experiments/worker_tail.py [--seconds 20] [--rounds 2] [TREE ...]

For each tree (default: this one), in turn and ``--rounds`` times: an instrument node of that tree, as ``endo-ik
serve`` builds it (the shipped model warmed up, recording to a temporary folder, ``gc.freeze()``), in a process of
its own listening on a free loopback port; a client in another process streams targets along smooth paths of the
instrument at 1 kHz (:func:`service.tools.stream.stream`). The worker's call that takes the waiting targets
(``InstrumentNode._take_targets``: decode, solve, send, the records handed over or written) is timed from the
outside, so a tree older than ``…/status``'s ``busy_us`` is measured the same way. Printed per run: the stream's
target → result p50 / p99.9 / max and its unanswered share, then the worker's wall time per wake p50 / p99 / p99.9 /
max and how many wakes took over a millisecond (at 1 kHz: the next target waited).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_NODE = r"""
import gc, json, sys, tempfile, time
from pathlib import Path
tree, endpoint, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
sys.path.insert(0, tree)
import zenoh
from service.edge.app import load_instrument, load_solver
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX, InstrumentSettings, RecorderConfig
from service.edge.handler import RequestHandler
from service.edge.node import InstrumentNode, _Sequence
from service.edge.recorder import Recorder
from service.edge.wire import Workspace
from service.edge.zenoh_config import zenoh_config
instrument, settings = load_instrument(InstrumentSettings(DEFAULT_INSTRUMENT))
accepted = load_solver(settings, instrument)
solver = getattr(accepted, "solver", accepted)
RequestHandler(solver, settings, Workspace.of(instrument)).warm_up()
walls = []
with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config("peer", listen=(endpoint,))) as session:
    recorder = Recorder(RecorderConfig(folder=Path(tmp)), {"endo_ik": "worker_tail"}).start()
    node = InstrumentNode(settings, solver, session, DEFAULT_PREFIX, recorder, _Sequence())
    take = node._take_targets
    def timed(*args):
        t0 = time.perf_counter_ns()
        take(*args)
        walls.append(time.perf_counter_ns() - t0)
    node._take_targets = timed
    node.start()
    gc.collect()
    gc.freeze()
    print("ready", flush=True)
    sys.stdin.readline()  # the client is done
    node.close()
    recorder.close()
print(json.dumps(walls), flush=True)
"""
_CLIENT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import zenoh
from service.core.kinematics import Instrument
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.zenoh_config import client_config
from service.tools import stream
endpoint, seconds = sys.argv[2], float(sys.argv[3])
inst = Instrument.default()
payloads = stream.target_payloads(inst, stream.smooth_path(inst, int(1000 * seconds), 1000.0))
key = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"
with zenoh.open(client_config(endpoint)) as session:
    run = stream.stream(session, f"{key}/target", f"{key}/result", payloads, 1000.0)
print(json.dumps(run.summary()), flush=True)
"""


def run_once(tree: Path, seconds: float) -> dict:
    """One stream against ``tree``'s node: the stream's summary and the worker's wall times (µs)."""
    sys.path.insert(0, str(ROOT))
    from service.tools.spawn import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    node = subprocess.Popen([sys.executable, "-c", _NODE, str(tree), endpoint, str(seconds)], cwd=tree,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert node.stdout is not None and node.stdin is not None
        if node.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the node of {tree} did not start")
        client = subprocess.run([sys.executable, "-c", _CLIENT, str(ROOT), endpoint, str(seconds)],
                                capture_output=True, text=True, check=True)
        node.stdin.write("done\n")
        node.stdin.flush()
        walls = np.array(json.loads(node.stdout.readline())) / 1e3
    finally:
        node.wait(timeout=60)
    return {"stream": json.loads(client.stdout.strip().splitlines()[-1]), "walls_us": walls[1000:]}  # warm-up out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trees", nargs="*", type=Path, default=[ROOT])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    print("| tree | round | p50 µs | p99.9 µs | max µs | unanswered | worker p50 µs | p99 | p99.9 | max | "
          "wakes over 1 ms |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for r in range(args.rounds):
        for tree in args.trees:
            got = run_once(tree.resolve(), args.seconds)
            s, w = got["stream"], got["walls_us"]
            p = np.percentile(w, [50, 99, 99.9])
            print(f"| {tree} | {r + 1} | {s['p50']:.0f} | {s['p99.9']:.0f} | {s['max']:.0f} | "
                  f"{s['unanswered_pct']:.2f} % | {p[0]:.0f} | {p[1]:.0f} | {p[2]:.0f} | {w.max():.0f} | "
                  f"{int((w > 1000).sum())} of {len(w)} |", flush=True)
            time.sleep(1.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
