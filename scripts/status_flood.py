"""A monitor's status flood beside a console's solves and targets: their latency, unloaded and flooded, a table.

    python scripts/status_flood.py [--n 200] [--flood 5000]

The service as ``make serve`` starts it (the local demo: a console and a monitor of its own), on a free loopback
port. The console's solve round trip (query → reply) and target → result (put → the result on ``…/result``) are
timed ``--n`` times unloaded, then again while the monitor keeps ``--flood`` status queries in flight (asked
without waiting for their answers). Status queries have their own queue and worker: the flood should change
neither the console's latency (beyond the CPU the flood itself takes) nor make any solve busy.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from service.core.kinematics import Instrument
from service.edge.site import existing_local_site
from service.edge.wire import pack, pose_fields
from service.tools import spawn

FLOOD = """
import json, signal, sys, time, zenoh
config = zenoh.Config.from_file(sys.argv[1])
config.insert_json5("connect/endpoints", json.dumps([sys.argv[2]]))
answered = {"ok": 0, "busy": 0}
def on_reply(reply):
    answered["ok" if reply.ok is not None else "busy"] += 1
def report(*_):
    print(f"{answered['ok']} status answered, {answered['busy']} answered busy", flush=True)
    sys.exit(0)
signal.signal(signal.SIGTERM, report)
with zenoh.open(config) as monitor:
    for i in range(int(sys.argv[3])):
        monitor.get("endo/ik/left/status", on_reply, timeout=10.0)
        if i % 50 == 49:
            time.sleep(0.001)
    time.sleep(30)
"""


def measure(console: zenoh.Session, n: int, rng: np.random.Generator, tag: str) -> tuple[list[float], list[float], int]:
    inst = Instrument.default()
    arrived: dict[str, float] = {}
    done = threading.Condition()

    def on_result(sample: zenoh.Sample) -> None:
        rid = msgpack.unpackb(sample.payload.to_bytes()).get("id")
        with done:
            arrived[str(rid)] = time.perf_counter()
            done.notify_all()

    sub = console.declare_subscriber("endo/ik/left/result", on_result)
    time.sleep(0.3)
    solves, targets, busy = [], [], 0
    try:
        for i in range(n):
            payload = pack({"id": f"{tag}-s{i}", **pose_fields(inst.fk(inst.random_q(rng)))})
            t0 = time.perf_counter()
            replies = list(console.get("endo/ik/left/solve", payload=payload, timeout=10.0))
            solves.append((time.perf_counter() - t0) * 1e3)
            if not replies or replies[0].ok is None:
                busy += 1
            rid = f"{tag}-t{i}"
            t0 = time.perf_counter()
            console.put("endo/ik/left/target", pack({"id": rid, **pose_fields(inst.fk(inst.random_q(rng)))}))
            with done:
                done.wait_for(lambda rid=rid: rid in arrived, timeout=10.0)
            targets.append((arrived.get(rid, float("nan")) - t0) * 1e3)
    finally:
        sub.undeclare()
    return solves, targets, busy


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=200, help="solves and targets per phase (default 200)")
    parser.add_argument("--flood", type=int, default=5000, help="status queries the monitor keeps asking")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        svc = spawn.start(Path(tmp) / "rec", "--log-level", "warning")
        rng = np.random.default_rng(3)
        rows = []
        try:
            with zenoh.open(spawn.client_config(svc.port, "console")) as console:
                measure(console, 20, rng, "warm")
                phases = {"unloaded": measure(console, args.n, rng, "quiet")}
                # the monitor is a process of its own, as it would be (its own interpreter, its own GIL)
                site = existing_local_site()
                assert site is not None
                flooder = subprocess.Popen([sys.executable, "-c", FLOOD, str(site.client_config("monitor")),
                                            spawn.loopback(svc.port), str(args.flood)], stdout=subprocess.PIPE,
                                           text=True)
                time.sleep(0.5)
                phases["status flood"] = measure(console, args.n, rng, "flood")
                flooder.terminate()
                answered = flooder.communicate(timeout=30)[0].strip() or "(stopped before its count)"
            for name, (solves, targets, busy) in phases.items():
                rows.append(f"| {name} | {np.percentile(solves, 50):.2f} | {np.percentile(solves, 99):.2f} | "
                            f"{np.nanpercentile(targets, 50):.2f} | {np.nanpercentile(targets, 99):.2f} | {busy} |")
            base, loaded = phases["unloaded"], phases["status flood"]
            ratio_s = np.percentile(loaded[0], 50) / np.percentile(base[0], 50)
            ratio_t = np.nanpercentile(loaded[1], 50) / np.nanpercentile(base[1], 50)
        finally:
            spawn.stop(svc)
    print(f"console's latency, ms ({args.n} solves and {args.n} targets a phase); the monitor's flood: {answered}\n")
    print("| phase | solve p50 | solve p99 | target→result p50 | target→result p99 | solves refused |")
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))
    print(f"\nflooded / unloaded, p50: solve {ratio_s:.2f}x, target→result {ratio_t:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
