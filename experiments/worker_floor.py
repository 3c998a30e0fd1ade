"""The least a Python worker can spend on a target on this machine, beside the service's worker path.

    .venv/bin/python experiments/worker_floor.py [--n 3000] [--sleep-ms 0.8]

The floor: what any worker in Python must do for one target of a 1 kHz stream, and nothing else: unpack the msgpack
payload, build the pose (the decoder's :func:`~service.edge.wire.pose_matrix`), run the shipped model's fused loop
(``FusedLoop.run``: every policy step in one compiled call), pack a joint command and a result (fewer fields than
an IKResult) and put both on Zenoh. No checks, no result building, no counters, no recording. Beside it, the
service's own worker path (``InstrumentNode._serve``, recording to a temporary folder, as
``scripts/worker_cost.py`` drives it). Each is timed per target (the worker thread's CPU, p50 and mean after the
first 500) back to back and with ``--sleep-ms`` of sleep before each target, as a worker waits for the next one of
a stream (``experiments/cold_cache.py``: after a millisecond's idle every call costs two to four times as much).
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from service.edge.app import load_instrument, load_solver
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX, InstrumentSettings, RecorderConfig
from service.edge.handler import RequestHandler
from service.edge.node import InstrumentNode, _Pending, _Sequence
from service.edge.recorder import Recorder
from service.edge.wire import MSGPACK, Workspace, pose_matrix, quaternion_norm
from service.edge.zenoh_config import zenoh_config
from service.tools import stream


def per_target_cpu_us(call: Callable[[bytes], None], payloads: list[bytes], sleep_s: float) -> tuple[float, float]:
    """``(p50, mean)`` of the thread's CPU per ``call(payload)``, µs, after the first 500, with ``sleep_s`` before
    each."""
    times = []
    for payload in payloads:
        if sleep_s:
            time.sleep(sleep_s)
        c0 = time.thread_time_ns()
        call(payload)
        times.append(time.thread_time_ns() - c0)
    kept = np.array(times[500:]) / 1e3
    return float(np.median(kept)), float(kept.mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=3000, help="targets per case (default 3000)")
    parser.add_argument("--sleep-ms", type=float, default=0.8)
    args = parser.parse_args(argv)
    instrument, settings = load_instrument(InstrumentSettings(DEFAULT_INSTRUMENT))
    solver = load_solver(settings, instrument).solver
    RequestHandler(solver, settings, Workspace.of(instrument)).warm_up()
    assert solver.fused is not None
    fused, tols = solver.fused, solver._tolerances(solver.tolerance)
    payloads = stream.target_payloads(instrument, stream.smooth_path(instrument, args.n, 1000.0))
    with tempfile.TemporaryDirectory() as tmp, zenoh.open(zenoh_config("peer")) as session:
        joints, results = session.declare_publisher("floor/joints"), session.declare_publisher("floor/result")
        q = [np.array(settings.home_q, dtype=np.float64)]

        def floor(payload: bytes) -> None:
            m = msgpack.unpackb(payload)
            quat = m["orientation"]
            path, steps, errors, _ = fused.run(pose_matrix(m["position"], quat, quaternion_norm(quat)), q[0], tols)
            q[0] = path[-1].copy()
            listed = q[0].tolist()
            joints.put(msgpack.packb({"id": m["id"], "step": len(path) - 1, "q": listed, "final": True,
                                      "stamp_ns": time.time_ns()}))
            results.put(msgpack.packb({"id": m["id"], "status": "reached", "q": listed,
                                       "position_error_mm": errors[0], "orientation_error_deg": errors[1],
                                       "steps": steps, "stamp_ns": time.time_ns()}))

        recorder = Recorder(RecorderConfig(folder=Path(tmp)), {"endo_ik": "worker_floor"}).start()
        node = InstrumentNode(settings, solver, session, DEFAULT_PREFIX, recorder, _Sequence()).start()
        sequence = _Sequence()

        def serve(payload: bytes) -> None:
            with node._busy:
                node._serve(_Pending(sequence.next(), payload, time.time_ns(), "target", encoding=MSGPACK))

        gc.collect()
        gc.freeze()
        try:
            print(f"| worker CPU per target, µs (p50 / mean) | back to back | {args.sleep_ms:g} ms of sleep before "
                  "each |\n|---|---|---|")
            for name, call in (("the floor: unpack, pose, fused loop, two packs, two puts", floor),
                               ("the service's worker path (InstrumentNode._serve, recording)", serve)):
                warm = per_target_cpu_us(call, payloads, 0.0)
                cold = per_target_cpu_us(call, payloads, args.sleep_ms / 1e3)
                print(f"| {name} | {warm[0]:.0f} / {warm[1]:.0f} | {cold[0]:.0f} / {cold[1]:.0f} |", flush=True)
        finally:
            node.close()
            recorder.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
