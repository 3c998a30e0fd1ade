"""``endo-ik bench service``: target→result latency over Zenoh beside the bare Zenoh round trip, one run.

The service runs as its own process (started here on a free loopback port unless ``--connect`` names
one). In the same run, one request at a time: ``ping`` gets (answered in the service's Zenoh callback,
no solve: the bare round trip through the same link and process) and target puts timed until their
IKResult arrives on ``…/result``, for teleoperation-sized moves and for random targets.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from service import harness
from service.kinematics import Instrument
from service.rotations import quaternion_from_matrix
from service.wire import ENCODING, pack


@dataclass
class _Waiter:
    expected: Any = None
    event: threading.Event = field(default_factory=threading.Event)
    result: dict | None = None

    def __call__(self, sample: zenoh.Sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if msg.get("id") == self.expected:
            self.result = msg
            self.event.set()


def _percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"n": len(a), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _target(inst: Instrument, q: np.ndarray, rid: str) -> bytes:
    T = inst.fk(q)
    return pack({"id": rid, "position": T[:3, 3].tolist(), "orientation": quaternion_from_matrix(T[:3, :3]).tolist()})


def bench_service(n: int = 300, connect: str | None = None, seed: int = 1, instrument_name: str = "left",
                  prefix: str = "endo/ik") -> dict[str, Any]:
    """Measure; returns the numbers (µs) that :func:`service_table` prints."""
    inst = Instrument.default()
    service = None
    tmp = tempfile.TemporaryDirectory()
    if connect is None:
        service = harness.start(Path(tmp.name) / "recordings", "--log-level", "warning", flush_seconds=1.0)
        connect = f"tcp/127.0.0.1:{service.port}"
    key = f"{prefix}/{instrument_name}"
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    try:
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([connect]))
        config.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(config) as session:
            waiter = _Waiter()
            session.declare_subscriber(f"{key}/result", waiter)
            querier = session.declare_querier(f"{key}/ping", timeout=5.0)
            time.sleep(0.5)
            for _ in range(20):  # warm-up: connections, caches
                list(querier.get(payload=b"x"))
            ping = []
            for _ in range(n):
                t0 = time.perf_counter_ns()
                replies = list(querier.get(payload=b"x"))
                ping.append((time.perf_counter_ns() - t0) / 1e3)
                assert replies and replies[0].ok is not None
            out["zenoh_round_trip_us"] = _percentiles(ping)

            def put_and_wait(q: np.ndarray, rid: str) -> tuple[float, dict]:
                waiter.expected, waiter.result = rid, None
                waiter.event.clear()
                payload = _target(inst, q, rid)
                t0 = time.perf_counter_ns()
                session.put(f"{key}/target", payload, encoding=ENCODING)
                if not waiter.event.wait(10.0):
                    raise TimeoutError(f"no result for {rid}")
                assert waiter.result is not None
                return (time.perf_counter_ns() - t0) / 1e3, waiter.result

            for case in ("teleoperation", "random"):
                latency, solve, statuses = [], [], []
                q = inst.random_q(rng)
                put_and_wait(q, f"{case}-warm")
                for i in range(n):
                    if case == "teleoperation":  # a small move from where the instrument is
                        q = inst.clamp(q + rng.normal(0, [0.2, 0.01, 0.01, 0.01, 0.01]))
                    else:
                        q = inst.random_q(rng)
                    dt, result = put_and_wait(q, f"{case}-{i}")
                    latency.append(dt)
                    solve.append(result["solve_time_us"])
                    statuses.append(result["status"])
                out[f"{case}_target_to_result_us"] = _percentiles(latency)
                out[f"{case}_solve_us"] = _percentiles(solve)
                out[f"{case}_reached"] = statuses.count("reached") / len(statuses)
    finally:
        if service is not None:
            harness.stop(service)
        tmp.cleanup()
    out["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                      "cpus": os.cpu_count()}
    return out


def service_table(r: dict[str, Any]) -> str:
    rows = [("bare Zenoh round trip (ping get)", r["zenoh_round_trip_us"])]
    for case in ("teleoperation", "random"):
        rows.append((f"{case}: target put → IKResult received", r[f"{case}_target_to_result_us"]))
        rows.append((f"{case}: solve inside the service", r[f"{case}_solve_us"]))
    lines = ["| measured (one request at a time) | n | p50 µs | p99 µs | max µs | p50 / round trip |",
             "|---|---|---|---|---|---|"]
    rt = r["zenoh_round_trip_us"]["p50"]
    for name, s in rows:
        lines.append(f"| {name} | {s['n']} | {s['p50']:.0f} | {s['p99']:.0f} | {s['max']:.0f} | {s['p50'] / rt:.1f} |")
    for case in ("teleoperation", "random"):
        over = r[f"{case}_target_to_result_us"]["p50"] - r[f"{case}_solve_us"]["p50"]
        lines.append(f"\n{case}: target→result p50 − solve p50 = {over:.0f} µs "
                     f"({over / rt:.1f} bare round trips); reached {100 * r[f'{case}_reached']:.1f} %")
    return "\n".join(lines) + "\n"


def write(results: dict[str, Any], table: str, out: Path | None) -> None:
    print(table)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_service.json").write_text(json.dumps(results, indent=2) + "\n")
        (out / "bench_service.md").write_text(table)
