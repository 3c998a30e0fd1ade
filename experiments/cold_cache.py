"""What a millisecond between two targets costs: the same calls back to back and with a sleep before each.

    .venv/bin/python experiments/cold_cache.py [--sleep-ms 0.8] [--n 1500]

The shipped model on Table I, the targets of a 1 kHz stream along smooth paths of the instrument
(:mod:`service.tools.stream`). Each call is timed (p50, µs) first back to back, then with ``--sleep-ms`` of sleep
before each one, as a worker waits for the next target of a stream: the whole solve (``nearest``, from the last
answer), one compiled kernel (the pose errors), one onnxruntime call through the Python binding, and the decoder.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import numpy as np

from service.core.kernels.kinematics import pose_errors
from service.edge.app import load_instrument, load_solver
from service.edge.config import DEFAULT_INSTRUMENT, InstrumentSettings
from service.edge.wire import MSGPACK, Workspace, decode_target
from service.tools import stream


def p50_us(call: Callable[[int], object], n: int, sleep_s: float) -> float:
    """The median time of ``call(k)`` for ``k < n``, µs, with ``sleep_s`` of sleep before each (0: none)."""
    times = []
    for k in range(n):
        if sleep_s:
            time.sleep(sleep_s)
        t0 = time.perf_counter_ns()
        call(k)
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sleep-ms", type=float, default=0.8)
    parser.add_argument("--n", type=int, default=1500)
    args = parser.parse_args(argv)
    instrument, settings = load_instrument(InstrumentSettings(DEFAULT_INSTRUMENT))
    solver = load_solver(settings, instrument).solver
    workspace = Workspace.of(instrument)
    payloads = stream.target_payloads(instrument, stream.smooth_path(instrument, args.n, 1000.0))
    requests = [decode_target(p, instrument, workspace, MSGPACK, solver.goals) for p in payloads]
    q = [np.array(settings.home_q, dtype=np.float64)]
    assert solver.fused is not None
    session, binding = solver.fused._session, solver.fused._binding

    def solve(k: int) -> None:
        q[0] = solver.solve(requests[k].target2base, q[0], prefer="nearest").q

    calls: dict[str, Callable[[int], object]] = {
        "solve (nearest, from the last answer)": solve,
        "one compiled kernel (pose errors)": lambda k: pose_errors(q[0], requests[k].target2base, solver.chain),
        "one onnxruntime call (binding)": lambda k: session.run_with_iobinding(binding),
        "decode_target": lambda k: decode_target(payloads[k], instrument, workspace, MSGPACK, solver.goals),
    }
    print(f"| call | back to back, p50 µs | {args.sleep_ms:g} ms of sleep before each, p50 µs | ratio |\n"
          "|---|---|---|---|")
    for name, call in calls.items():
        warm, cold = p50_us(call, args.n, 0.0), p50_us(call, args.n, args.sleep_ms / 1e3)
        print(f"| {name} | {warm:.1f} | {cold:.1f} | {cold / warm:.1f}× |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
