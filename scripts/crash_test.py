"""kill -9 the service at random moments while it records, twenty times; measure what each crash lost.

    python scripts/crash_test.py [--runs 20] [--rate 200]

Each run starts the service on the same recordings folder (so it must repair the file the previous
kill left), streams targets at ``--rate`` and kills it with SIGKILL after a random 0.5–3 s. Then every
file must read to its last flush: the loss of a run is the time between the last request its file
holds and the kill (bounded by the 1 s flush period plus the chunk being written). Prints a line per
run and the worst loss; exits 1 if any file is unreadable or a loss exceeds 1.5 s.
"""

from __future__ import annotations

import argparse
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.mcap_files import is_finished, read_complete_records
from service.edge.wire import ENCODING, pack
from service.tools import spawn as harness

KEY = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"  # the service's default instrument


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--rate", type=float, default=200.0)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    worst, bad = 0.0, 0
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "rec"
        for run in range(args.runs):
            before = set(folder.glob("*.mcap")) if folder.exists() else set()
            svc = harness.start(folder, "--log-level", "warning", flush_seconds=1.0)
            repaired = "repaired unfinished recording" in svc.log()
            kill_after = rng.uniform(0.5, 3.0)
            sent = 0
            with zenoh.open(harness.client_config(svc.port)) as session:
                t0 = time.perf_counter()
                while time.perf_counter() - t0 < kill_after:
                    session.put(f"{KEY}/target", pack({"id": f"r{run}-{sent}", "position": [0.0, 0.0, 56.5],
                                                               "orientation": [0.0, 0.0, 1.0, 0.0]}), encoding=ENCODING)
                    sent += 1
                    time.sleep(1.0 / args.rate)
                kill_ns = time.time_ns()
                harness.stop(svc, sig=signal.SIGKILL)
            new = sorted(set(folder.glob("*.mcap")) - before)
            _, channels, messages, _, _truncated = read_complete_records(new[-1])
            requests = {c.id for c in channels if c.topic.endswith("/request")}
            times = [m.log_time for m in messages if m.channel_id in requests]
            lost_s = (kill_ns - max(times)) / 1e9 if times else kill_after
            previous_ok = all(is_finished(p) for p in before)
            worst = max(worst, lost_s)
            ok = previous_ok and lost_s <= 1.5 and (run == 0 or repaired)
            bad += not ok
            print(f"run {run:2d}: killed after {kill_after:.2f} s, {sent} targets sent, {len(times)} recorded, "
                  f"lost the last {lost_s:.2f} s; earlier files finished: {previous_ok}; "
                  f"restart repaired the previous file: {repaired if run else '-'}", flush=True)
        final = harness.start(folder, "--log-level", "warning")
        harness.stop(final)
        unreadable = [p for p in folder.glob("*.mcap") if not is_finished(p)]
    print(f"worst loss {worst:.2f} s over {args.runs} kills; "
          f"unreadable files after the last restart: {len(unreadable)}")
    return 1 if bad or unreadable else 0


if __name__ == "__main__":
    sys.exit(main())
