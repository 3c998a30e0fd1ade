"""How long the first requests after the ready line take on a fresh clone: a table.

    python scripts/first_answers.py [--warm-cache]

A fresh clone has no compiled kernels: by default the service starts as ``make serve`` starts it (``endo-ik
serve``, its defaults) with an empty compiled-kernel cache (``NUMBA_CACHE_DIR`` a new folder), so that it compiles
every kernel itself. Once its log says ready, a client sends, each once and in this order, the requests whose
kernels a solve at home does not reach: a best effort (a pose beyond the instrument's reach), a position goal and
a position-priority goal, then a reachable pose; each line is the time from the ready line to its answer, and the
answer's own time.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import zenoh

from service.edge.wire import pack
from service.tools.spawn import client_config, free_port, loopback

REQUESTS = {
    "best effort (beyond reach)": {"id": "be", "position": [12.0, 0.0, 50.0], "orientation": [0.0, 0.0, 1.0, 0.0]},
    "position goal": {"id": "pg", "position": [3.0, 2.0, 55.0]},
    "position priority": {"id": "pr", "position": [-3.0, 2.0, 54.0], "orientation": [0.0, 0.0, 1.0, 0.0],
                          "priority": "position"},
    "reachable pose": {"id": "re", "position": [-7.4923, -5.2385, 56.8988],
                       "orientation": [0.144254039, -0.031966349, -0.988893118, 0.016103584]},
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--warm-cache", action="store_true", help="keep the compiled-kernel cache there is")
    args = parser.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ)
        if not args.warm_cache:
            env["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba-cache")
        log = Path(tmp) / "serve.log"
        started = time.monotonic()
        with log.open("w") as out:
            proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--listen", loopback(port),
                                     "--recordings", str(Path(tmp) / "rec")], stdout=out, stderr=subprocess.STDOUT,
                                    env=env)
        try:
            while " ready: " not in log.read_text():
                if proc.poll() is not None or time.monotonic() - started > 300:
                    raise SystemExit(f"the service did not start:\n{log.read_text()}")
                time.sleep(0.01)
            ready = time.monotonic()
            rows = [f"| ready line | {ready - started:.1f} s after start | |"]
            with zenoh.open(client_config(port)) as session:
                for name, request in REQUESTS.items():
                    replies = list(session.get("endo/ik/left/solve", payload=pack(request), timeout=30.0))
                    body = replies[0].ok if replies and replies[0].ok is not None else (
                        replies[0].err if replies else None)
                    answer = msgpack.unpackb(body.payload.to_bytes()) if body is not None else {}
                    rows.append(f"| {name}: {answer.get('status', 'no answer')} | {time.monotonic() - ready:.3f} s "
                                f"after ready | {answer.get('solve_time_us', float('nan')) / 1e3:.1f} ms |")
        finally:
            proc.terminate()
            proc.wait(timeout=10)
    cache = "warm cache" if args.warm_cache else "empty compiled-kernel cache (a fresh clone)"
    print(f"endo-ik serve, {cache}; requests one after another\n")
    print("| request | answered | its solve |\n|---|---|---|\n" + "\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
