"""Where a 1 kHz stream's conflated targets come from: the target worker's wakes logged against the client's sends.

    .venv/bin/python experiments/stream_stalls.py [--seconds 20] [--schedstat] [--compression zstd|lz4|none]

Starts ``endo-ik serve`` (recording) in a child process with the target worker's ``_take_targets`` wrapped: per wake
its start and end (``perf_counter_ns``, the same clock as the client's across processes), the thread's CPU time, the
first and last target taken (their ids); beside it every collection of the garbage collector
(``gc.callbacks``) and every chunk finalization of the recorder. Streams the bench's 1 kHz targets
(:mod:`service.tools.stream`) from this process, stops the service, and sorts each wake that took two targets or more
(the older ones conflated):

- **the worker idle**: it had finished the previous target before the first of these was sent, so it was woken
  late: the wake's delay after that send (p50, p90); with ``--schedstat`` the thread's run-queue wait before it (read
  from ``/proc/thread-self/schedstat`` at each wake: about 50 µs each, which the worker's time then includes), ~0
  when the target was not yet in its channel;
- **the worker busy**: the previous wake's stretch was still running: its wall and CPU time, and how many held a
  collection over 300 µs.

Then the collections in the stream per generation and the chunk finalizations (count, p50, max), and how many of the
conflating wakes fell within a millisecond of a finalization. ``--compression``: the recorder's chunks compressed
otherwise than as shipped (zstd), for this experiment only: how much of the conflation the compression's core
accounts for.
"""

from __future__ import annotations

import argparse
import atexit
import gc
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def serve_logged(out: str, argv: list[str], schedstat: bool, compression: str) -> int:
    """``endo-ik serve argv`` with the worker's wakes, the collections and the finalizations logged to ``out``*.npy."""
    import mcap.writer as mcap_writer

    import service.edge.node as node
    import service.edge.recorder as recorder

    if compression != "zstd":
        writer = recorder.Writer
        kind = mcap_writer.CompressionType[compression.upper()]

        def other_writer(*args: Any, **kwargs: Any) -> Any:
            return writer(*args, **{**kwargs, "compression": kind})

        recorder.Writer = other_writer  # type: ignore[misc]

    wakes: list[tuple[int, ...]] = []
    collections: list[tuple[int, int, int]] = []
    finalizations: list[tuple[int, int]] = []
    take = node.InstrumentNode._take_targets

    class Counting:  # the channel, remembering the last target taken
        def __init__(self, channel: Any) -> None:
            self.channel = channel
            self.last: Any = None

        def try_recv(self) -> Any:
            sample = self.channel.try_recv()
            if sample is not None:
                self.last = sample
            return sample

    def waiting_ns() -> int:
        with open("/proc/thread-self/schedstat") as f:
            return int(f.read().split()[1])

    def logged_take(self: Any, channel: Any, first: Any) -> None:
        t0, cpu0 = time.perf_counter_ns(), time.thread_time_ns()
        queued = waiting_ns() if schedstat else 0
        counting = Counting(channel)
        take(self, counting, first)
        wakes.append((t0, time.perf_counter_ns(), cpu0, time.thread_time_ns(), queued,
                      msgpack.unpackb(first.payload.to_bytes())["id"],
                      msgpack.unpackb((counting.last or first).payload.to_bytes())["id"]))

    began = [0]

    def collected(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            began[0] = time.perf_counter_ns()
        else:
            collections.append((began[0], time.perf_counter_ns(), info["generation"]))

    finalize = mcap_writer.Writer._Writer__finalize_chunk  # type: ignore[attr-defined]

    def logged_finalize(self: Any) -> None:
        t0 = time.perf_counter_ns()
        finalize(self)
        finalizations.append((t0, time.perf_counter_ns()))

    node.InstrumentNode._take_targets = logged_take  # type: ignore[method-assign]
    mcap_writer.Writer._Writer__finalize_chunk = logged_finalize  # type: ignore[attr-defined]
    gc.callbacks.append(collected)

    def dump() -> None:
        np.save(f"{out}_wakes.npy", np.array(wakes, dtype=np.int64).reshape(-1, 7))
        np.save(f"{out}_gc.npy", np.array(collections, dtype=np.int64).reshape(-1, 3))
        np.save(f"{out}_chunks.npy", np.array(finalizations, dtype=np.int64).reshape(-1, 2))

    atexit.register(dump)
    from service.cli import main

    return main(argv)


def pct(values: np.ndarray, qs: tuple[float, ...] = (50, 90)) -> str:
    return " / ".join(f"{np.percentile(values, q):.0f}" for q in qs) if values.size else "–"


def report(out: str, sent: np.ndarray, schedstat: bool) -> None:
    w = np.load(f"{out}_wakes.npy")
    collections = np.load(f"{out}_gc.npy")
    chunks = np.load(f"{out}_chunks.npy")
    t0, t1, cpu0, cpu1, queued, first, last = w.T
    taken = last - first + 1
    previous_end = np.r_[0, t1[:-1]]
    idle = previous_end < sent[first]
    conflating = np.flatnonzero(taken >= 2)
    woken_late = [i for i in conflating if idle[i]]
    behind = [i for i in conflating if not idle[i] and i > 0]
    delay = (t0 - sent[first]) / 1e3
    wall, cpu = (t1 - t0) / 1e3, (cpu1 - cpu0) / 1e3
    in_stream = (collections[:, 0] > sent[0]) & (collections[:, 1] < sent[-1])
    gc_us = (collections[:, 1] - collections[:, 0]) / 1e3

    def holds_collection(i: int) -> bool:
        long = in_stream & (gc_us > 300)
        return bool(((collections[long, 0] < t1[i]) & (collections[long, 1] > t0[i])).any())

    print(f"\n{len(w)} wakes for {len(sent)} targets sent; {len(conflating)} took two or more, "
          f"{int((taken[conflating] - 1).sum())} targets conflated\n")
    print("| conflating wakes | count | p50 / p90 |\n|---|---|---|")
    print(f"| the worker idle: woken late, µs after the first target's send | {len(woken_late)} | "
          f"{pct(delay[woken_late])} |")
    if schedstat and woken_late:
        queue_us = (queued[woken_late] - queued[np.array(woken_late) - 1]) / 1e3
        print(f"| … its run-queue wait since the previous wake, µs | | {pct(queue_us)} |")
    previous = np.array(behind, dtype=int) - 1
    print(f"| the worker busy: the previous stretch's wall µs | {len(behind)} | {pct(wall[previous])} |")
    print(f"| … its CPU µs | | {pct(cpu[previous])} |")
    print(f"| … stretches that held a collection over 300 µs | {sum(holds_collection(i) for i in previous)} | |")
    print("\n| in the stream | count | µs p50 / p90 / max |\n|---|---|---|")
    for generation in (0, 1, 2):
        m = in_stream & (collections[:, 2] == generation)
        print(f"| collections of generation {generation} | {int(m.sum())} | {pct(gc_us[m], (50, 90, 100))} |")
    chunk_us = (chunks[:, 1] - chunks[:, 0]) / 1e3
    print(f"| chunk finalizations | {len(chunks)} | {pct(chunk_us, (50, 90, 100))} |")
    near = sum(bool(((chunks[:, 0] < t0[i]) & (chunks[:, 1] > sent[first[i]] - 1_000_000)).any()) for i in conflating)
    print(f"\nconflating wakes within 1 ms after or during a chunk finalization: {near} of {len(conflating)}; the "
          f"worker's stretches: wall µs p50 / p99 {pct(wall, (50, 99))}, CPU {pct(cpu, (50, 99))}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--schedstat", action="store_true", help="read the worker's run-queue wait at each wake")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                        help="the recorder's chunks (default zstd, as shipped)")
    parser.add_argument("--serve-logged", help=argparse.SUPPRESS)  # the child: where to log
    args, rest = parser.parse_known_args()
    if args.serve_logged:
        return serve_logged(args.serve_logged, rest, args.schedstat, args.compression)
    import zenoh

    from service.core.kinematics import Instrument
    from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
    from service.tools import spawn
    from service.tools import stream as st

    key = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"
    with tempfile.TemporaryDirectory() as tmp:
        out, port = str(Path(tmp) / "run"), spawn.free_port()
        command = [sys.executable, __file__, "--serve-logged", out, *(["--schedstat"] if args.schedstat else []),
                   "--compression", args.compression,
                   "serve", "--listen", spawn.loopback(port), "--recordings", str(Path(tmp) / "recordings"),
                   "--log-level", "warning"]
        proc = subprocess.Popen(command, env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            while not spawn.accepts(port):
                time.sleep(0.05)
            with zenoh.open(spawn.client_config(port, "monitor")) as session:
                while not any(r.ok is not None for r in session.get(f"{key}/status", timeout=1.0)):
                    time.sleep(0.1)
            inst = Instrument.default()
            payloads = st.target_payloads(inst, st.smooth_path(inst, int(1000 * args.seconds), 1000.0))
            with zenoh.open(spawn.client_config(port)) as session:
                run = st.stream(session, f"{key}/target", f"{key}/result", payloads, 1000.0, pid=proc.pid)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
        s = run.summary()
        print(f"1 kHz for {args.seconds:g} s: answered {s['answered']} of {s['sent']}, p50 {s['p50']:.0f} µs, "
              f"p99.9 {s['p99.9']:.0f}, max {s['max']:.0f}; the service's CPU per target outside Zenoh "
              f"{s['cpu_us_per_target_service']:.0f} µs")
        report(out, run.sent_ns, args.schedstat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
