"""Flood one instrument with targets while another client queries; report memory, drops and query latency.

    python scripts/flood.py [--rate 10000] [--seconds 10]

The service runs as its own process on a loopback port. Client A puts targets at ``--rate`` for
``--seconds``; client B, in its own session, sends a solve query every 50 ms. Printed: the service's
RSS before and after, targets sent / solved / dropped (counted by the service, and recorded), whether
the newest target was the one acted on last, and the queries' latency during the flood.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from service.core.kinematics import Instrument
from service.core.rotations import quaternion_from_matrix
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.wire import ENCODING, pack
from service.tools import spawn as harness
from service.tools.replay import read_recording

KEY = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"  # the service's default instrument


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=10_000.0)
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    inst = Instrument.default()
    rng = np.random.default_rng(0)
    payloads = []
    for _i in range(2000):
        T = inst.fk(inst.random_q(rng))
        payloads.append((T[:3, 3].tolist(), quaternion_from_matrix(T[:3, :3]).tolist()))
    with tempfile.TemporaryDirectory() as tmp:
        svc = harness.start(Path(tmp) / "rec", "--log-level", "warning", flush_seconds=1.0)
        try:
            rss_before = svc.rss_mib()
            latencies: list[float] = []
            stop = threading.Event()

            def querier() -> None:
                with zenoh.open(harness.client_config(svc.port)) as s:
                    k = 0
                    while not stop.is_set():
                        pos, quat = payloads[k % len(payloads)]
                        t0 = time.perf_counter()
                        replies = list(s.get(f"{KEY}/solve", payload=pack(
                            {"id": f"q-{k}", "position": pos, "orientation": quat}), timeout=10.0))
                        if replies and replies[0].ok is not None:
                            latencies.append((time.perf_counter() - t0) * 1e3)
                        k += 1
                        time.sleep(0.05)

            thread = threading.Thread(target=querier)
            thread.start()
            sent = 0
            with zenoh.open(harness.client_config(svc.port)) as session:
                pub = session.declare_publisher(f"{KEY}/target", encoding=ENCODING)
                t_start = time.perf_counter()
                while (elapsed := time.perf_counter() - t_start) < args.seconds:
                    if sent < elapsed * args.rate:
                        pos, quat = payloads[sent % len(payloads)]
                        pub.put(pack({"id": f"t-{sent}", "position": pos, "orientation": quat}))
                        sent += 1
                achieved = sent / (time.perf_counter() - t_start)
                last_id = f"t-{sent - 1}"
                time.sleep(2.0)
                stop.set()
                thread.join()
                reply = next(iter(session.get(f"{KEY}/status", timeout=5.0)))
                status = msgpack.unpackb(reply.ok.payload.to_bytes())
            rss_after = svc.rss_mib()
        finally:
            harness.stop(svc)
        rec = [r for p in sorted((Path(tmp) / "rec").glob("*.mcap")) for r in read_recording(p).requests]
        targets = [r for r in rec if r.source == "target"]
        solved = [r for r in targets if r.result is not None]
        recorded_drops = sum(r.dropped is not None for r in targets)
        last_solved = max(solved, key=lambda r: r.sequence).result["id"] if solved else None
    lat = np.array(latencies)
    print(f"targets put: {sent} in {args.seconds:.0f} s ({achieved:.0f}/s asked {args.rate:.0f}/s)")
    print(f"service counted: {status['requests']} requests, {status['dropped']} dropped; recorded: "
          f"{len(targets)} target requests, {len(solved)} solved, {recorded_drops} drops")
    print(f"last target put: {last_id}; last target solved: {last_solved}")
    print(f"service RSS: {rss_before:.1f} MiB before, {rss_after:.1f} MiB after")
    print(f"queries during the flood: {len(lat)} answered, latency ms p50 {np.percentile(lat, 50):.2f}, "
          f"p99 {np.percentile(lat, 99):.2f}, max {lat.max():.2f}")


if __name__ == "__main__":
    main()
