"""The service's own CPU per target, without the machine's load: the worker's path alone, in one process.

    python scripts/worker_cost.py [--targets 5000] [--rounds 3]

An instrument node as ``endo-ik serve`` builds it (the shipped model warmed up, the recorder writing to a temporary
folder, a Zenoh peer session) is handed the targets of a 1 kHz stream along smooth paths of the instrument
(:mod:`service.tools.stream`), one after the other, as its target worker takes them: decode, solve, the joint
command and the result published, the records handed to the recorder. Printed per round: the worker thread's CPU
per target (``time.thread_time_ns``), the whole process's (``time.process_time_ns``: with the recorder's writer,
which writes what the worker hands over), and the worker's wall time per target (p50, p99). Nothing subscribes
to what it publishes, so a put costs less than over a link: ``endo-ik bench service --rate 1000`` measures the
whole of it over Zenoh, where the machine's other threads (the client's, Zenoh's) share the cores.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from service.edge.app import load_instrument, load_solver
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX, InstrumentSettings, RecorderConfig
from service.edge.handler import RequestHandler
from service.edge.node import InstrumentNode, _Pending, _Sequence
from service.edge.recorder import Recorder
from service.edge.wire import MSGPACK, Workspace
from service.edge.zenoh_config import zenoh_config
from service.tools import stream


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=int, default=5000, help="targets per round (default 5000)")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    instrument, settings = load_instrument(InstrumentSettings(DEFAULT_INSTRUMENT))
    solver = load_solver(settings, instrument).solver
    RequestHandler(solver, settings, Workspace.of(instrument)).warm_up()
    payloads = stream.target_payloads(instrument, stream.smooth_path(instrument, args.targets * args.rounds, 1000.0))
    print("| round | targets | worker CPU µs/target | process CPU µs/target | wall p50 µs | wall p99 µs |\n"
          "|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config("peer")) as session:
        recorder = Recorder(RecorderConfig(folder=Path(tmp)), {"endo_ik": "worker_cost"}).start()
        node = InstrumentNode(settings, solver, session, DEFAULT_PREFIX, recorder, _Sequence()).start()
        gc.collect()
        gc.freeze()  # as serve does after its warm-up
        sequence = _Sequence()
        try:
            for r in range(args.rounds):
                walls = []
                recorder.drain()  # the round before it written: each round's process CPU is its own
                cpu0, process0 = time.thread_time_ns(), time.process_time_ns()
                for payload in payloads[r * args.targets:(r + 1) * args.targets]:
                    t0 = time.perf_counter_ns()
                    with node._busy:
                        node._serve(_Pending(sequence.next(), payload, time.time_ns(), "target", encoding=MSGPACK))
                    walls.append(time.perf_counter_ns() - t0)
                cpu = (time.thread_time_ns() - cpu0) / args.targets / 1e3
                recorder.drain()
                process = (time.process_time_ns() - process0) / args.targets / 1e3
                wall = np.percentile(walls, [50, 99]) / 1e3
                print(f"| {r + 1} | {args.targets} | {cpu:.0f} | {process:.0f} | {wall[0]:.0f} | {wall[1]:.0f} |",
                      flush=True)
        finally:
            node.close()
            recorder.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
