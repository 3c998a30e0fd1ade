"""What the recording leaves to the garbage collector and how long its chunks hold the GIL, before and after.

    .venv/bin/python experiments/recorder_gc.py [--targets 4000] [--rounds 3]

The worker's path in one process, as ``scripts/worker_cost.py`` builds it (the shipped model warmed up, the recorder
writing to a temporary folder, ``gc.freeze()`` after the warm-up as ``serve`` does), 0.8 ms idle between targets as
in a 1 kHz stream, in rounds that alternate two recorders in the same process:

- **before**: each record's channel spec a tuple of its own, and each message's index entry a ``(time, offset)``
  tuple written by mcap's ``MessageIndex.write`` (two ``struct.pack`` per message);
- **after** (as shipped): one spec tuple per channel (``recorder._msgpack_spec``), the index entries packed as they
  come (``mcap_fast.PackedIndex``).

Printed per round: the garbage collector's collections and time per target (``gc.callbacks``), its longest
collection, the objects the collector still tracks per target after the round's last 500 targets with it off (what
the next collection must walk), and the chunks' finalization (compression, index, writes) in the recorder's thread,
median and max; then the medians and the after/before ratios.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from mcap.records import MessageIndex
from mcap.writer import Writer

from service.edge import mcap_fast, recorder
from service.edge.app import load_instrument, load_solver
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX, InstrumentSettings, RecorderConfig
from service.edge.handler import RequestHandler
from service.edge.node import InstrumentNode, _Pending, _Sequence
from service.edge.wire import MSGPACK, Workspace
from service.edge.zenoh_config import zenoh_config
from service.tools import stream

IDLE_S = 0.0008


@contextmanager
def as_before() -> Iterator[None]:
    """The recorder as it was: a spec tuple per record, an index tuple per message and mcap's index writer."""
    spec, add, write = recorder._msgpack_spec, mcap_fast.PackedIndex.add, mcap_fast.PackedIndex.write
    recorder._msgpack_spec = lambda *parts: (recorder._MSGPACK, *parts)  # type: ignore[assignment]
    mcap_fast.PackedIndex.add = lambda self, t, o: self.records.append((t, o))  # type: ignore[method-assign]
    mcap_fast.PackedIndex.write = MessageIndex.write  # type: ignore[method-assign]
    try:
        yield
    finally:
        recorder._msgpack_spec = spec  # type: ignore[assignment]
        mcap_fast.PackedIndex.add, mcap_fast.PackedIndex.write = add, write  # type: ignore[method-assign]


def one_round(serve: Callable[[bytes], None], payloads: list[bytes], finalized: list[float]) -> dict[str, float]:
    collections: list[float] = []
    began = [0]

    def timed(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            began[0] = time.perf_counter_ns()
        else:
            collections.append((time.perf_counter_ns() - began[0]) / 1e3)

    finalized.clear()
    gc.callbacks.append(timed)
    try:
        for payload in payloads[:-500]:
            serve(payload)
            time.sleep(IDLE_S)
    finally:
        gc.callbacks.remove(timed)
    gc.collect()
    gc.disable()
    try:
        for payload in payloads[-500:]:
            serve(payload)
            time.sleep(IDLE_S)
        tracked = len(gc.get_objects(0)) / 500
    finally:
        gc.enable()
    n = len(payloads) - 500
    return {"collections": len(collections), "gc_us_per_target": sum(collections) / n,
            "gc_max_us": max(collections, default=0.0), "tracked_per_target": tracked,
            "finalize_ms_p50": float(np.median(finalized)) if finalized else float("nan"),
            "finalize_ms_max": max(finalized, default=float("nan"))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=int, default=4000, help="targets per round (default 4000)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of each (default 3)")
    args = parser.parse_args(argv)
    instrument, settings = load_instrument(InstrumentSettings(DEFAULT_INSTRUMENT))
    solver = load_solver(settings, instrument).solver
    RequestHandler(solver, settings, Workspace.of(instrument)).warm_up()
    n = args.targets + 500
    payloads = stream.target_payloads(instrument, stream.smooth_path(instrument, n * 2 * args.rounds + 500, 1000.0))
    finalized: list[float] = []
    finalize = Writer._Writer__finalize_chunk  # type: ignore[attr-defined]

    def timed_finalize(self: Writer) -> None:
        t0 = time.perf_counter_ns()
        finalize(self)
        finalized.append((time.perf_counter_ns() - t0) / 1e6)

    rows: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
    Writer._Writer__finalize_chunk = timed_finalize  # type: ignore[attr-defined]
    try:
        with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config("peer")) as session:
            rec = recorder.Recorder(RecorderConfig(folder=Path(tmp)), {"endo_ik": "recorder_gc"}).start()
            node = InstrumentNode(settings, solver, session, DEFAULT_PREFIX, rec, _Sequence()).start()
            sequence = _Sequence()

            def serve(payload: bytes) -> None:
                with node._busy:
                    node._serve(_Pending(sequence.next(), payload, time.time_ns(), "target", encoding=MSGPACK))

            try:
                for payload in payloads[:500]:
                    serve(payload)
                rec.drain()
                gc.collect()
                gc.freeze()  # as serve does after its warm-up
                k = 500
                print("| round | recorder | collections | GC µs/target | longest collection µs | tracked objects "
                      "left/target | chunk finalization ms p50 / max |\n|---|---|---|---|---|---|---|")
                for r in range(args.rounds):
                    for which in (("before", "after") if r % 2 == 0 else ("after", "before")):
                        rec.flush()  # each round its own chunks
                        chunk = payloads[k:k + n]
                        k += n
                        if which == "before":
                            with as_before():
                                row = one_round(serve, chunk, finalized)
                                rec.flush()
                        else:
                            row = one_round(serve, chunk, finalized)
                            rec.flush()
                        rows[which].append(row)
                        print(f"| {r + 1} | {which} | {row['collections']:.0f} | {row['gc_us_per_target']:.2f} | "
                              f"{row['gc_max_us']:.0f} | {row['tracked_per_target']:.1f} | "
                              f"{row['finalize_ms_p50']:.2f} / {row['finalize_ms_max']:.2f} |", flush=True)
            finally:
                node.close()
                rec.close()
    finally:
        Writer._Writer__finalize_chunk = finalize  # type: ignore[attr-defined]
    keys = ("gc_us_per_target", "gc_max_us", "tracked_per_target", "finalize_ms_p50")
    print("\n| median of the rounds | " + " | ".join(keys) + " |\n|---|" + "---|" * len(keys))
    for which in ("before", "after"):
        medians = [np.median([row[key] for row in rows[which]]) for key in keys]
        print(f"| {which} | " + " | ".join(f"{m:.2f}" for m in medians) + " |")
    ratios = [np.median([a[key] / b[key] for a, b in zip(rows["after"], rows["before"], strict=True) if b[key]])
              for key in keys]
    print("| after / before | " + " | ".join(f"{x:.2f}" for x in ratios) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
