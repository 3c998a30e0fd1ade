"""Soak: a haptic master's 1 kHz stream for N minutes with queries beside it; per-window memory, latency, drops.

    python scripts/soak.py [--minutes 30] [--rate 1000] [--window 30] [--warmup 1] [-- SERVE OPTIONS]

The service runs as its own process on a loopback port (``service/tools/spawn.py``), recording to a
temporary folder (or ``--recordings``). One client session puts teleoperation targets at ``--rate``
(a random walk of small moves inside the limits, as ``endo-ik bench service`` makes them) and takes
every IKResult, matched to its target by id; another session sends a query every second beside it,
alternately a ``status`` and a ``solve``. Every ``--window`` seconds one line: the service's RSS
(``/proc/PID/status`` VmRSS), target→result p50/p99 of the targets answered in the window, targets
p99.9/max, targets sent, answered and dropped (conflated: counted by the service), the service's CPU per target
(all of it, and the part outside Zenoh's runtime threads: :func:`service.tools.stream.thread_cpu_s`), the queries'
p50/p99, and the recording folder's size. At the end a summary: the RSS growth after the ``--warmup`` windows, the
spread of the windows' p99, the totals. Exit code 1 when the service died, the recording failed, or
a query went unanswered.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from service.core.kinematics import Instrument
from service.core.rotations import quaternion_from_matrix
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.wire import ENCODING, pack
from service.tools import spawn as harness
from service.tools.stream import thread_cpu_s

KEY = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"
WALK = 20_000  # targets of the precomputed walk; played forward then backward, so it never jumps
MOVE_SIGMA = (0.025, 0.00125, 0.00125, 0.00125, 0.00125)  # per target (1 ms at 1 kHz), mm then rad: an eighth
# of endo-ik bench service's teleoperation move, still 25 mm/s


def folder_bytes(folder: Path) -> int:
    total = 0
    for p in folder.glob("*.mcap"):
        try:
            total += p.stat().st_size
        except OSError:
            pass
    return total


def walk(inst: Instrument, n: int, seed: int) -> list[tuple[list[float], list[float]]]:
    """``n`` poses (position mm, quaternion) of a random walk of small moves inside the limits."""
    rng = np.random.default_rng(seed)
    q = inst.clamp(inst.random_q(rng) * 0.5)
    out = []
    for _ in range(n):
        q = inst.clamp(q + rng.normal(0, MOVE_SIGMA))
        T = inst.fk(q)
        out.append((T[:3, 3].tolist(), quaternion_from_matrix(T[:3, :3]).tolist()))
    return out


@dataclass
class Window:
    sent: int = 0
    answered: int = 0
    latency_ms: list[float] = field(default_factory=list)
    query_ms: list[float] = field(default_factory=list)
    queries_failed: int = 0


class Stream:
    """Targets out at a fixed rate, results in (matched by id); the counts of the current window."""

    def __init__(self, session: zenoh.Session, poses: list[tuple[list[float], list[float]]], rate: float) -> None:
        self.poses, self.rate = poses + poses[::-1], rate
        self.lock = threading.Lock()
        self.window = Window()
        self.sent_at: dict[int, int] = {}
        self.stop = threading.Event()
        self.late = 0  # puts more than one period behind the schedule (the client's own lag)
        self.pub = session.declare_publisher(f"{KEY}/target", encoding=ENCODING)
        self.sub = session.declare_subscriber(f"{KEY}/result", self._on_result)

    def _on_result(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter_ns()
        rid = msgpack.unpackb(sample.payload.to_bytes()).get("id")
        if not isinstance(rid, int):
            return
        with self.lock:
            t0 = self.sent_at.pop(rid, None)
            if t0 is not None:
                self.window.answered += 1
                self.window.latency_ms.append((now - t0) / 1e6)
            if len(self.sent_at) > 5000:  # conflated targets never get a result: forget the oldest
                for k in sorted(self.sent_at)[:2500]:
                    del self.sent_at[k]

    def run(self) -> None:
        period = 1.0 / self.rate
        t0 = time.perf_counter()
        k = 0
        while not self.stop.is_set():
            due = t0 + k * period
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            elif -wait > period:
                self.late += 1
            pos, quat = self.poses[k % len(self.poses)]
            payload = pack({"id": k, "position": pos, "orientation": quat})
            with self.lock:
                self.sent_at[k] = time.perf_counter_ns()
                self.window.sent += 1
            self.pub.put(payload)
            k += 1

    def take(self) -> Window:
        with self.lock:
            w, self.window = self.window, Window()
        return w


def querier(port: int, stream: Stream, poses: list, status: dict, stop: threading.Event) -> None:
    """A query a second, alternately status and solve; the newest status kept in ``status``."""
    with zenoh.open(harness.client_config(port)) as s:
        k = 0
        while not stop.wait(1.0):
            if k % 2 == 0:
                key, payload = f"{KEY}/status", None
            else:
                pos, quat = poses[(k * 7919) % len(poses)]
                key, payload = f"{KEY}/solve", pack({"id": f"q-{k}", "position": pos, "orientation": quat})
            t0 = time.perf_counter_ns()
            replies = list(s.get(key, payload=payload, encoding=ENCODING, timeout=10.0))
            dt = (time.perf_counter_ns() - t0) / 1e6
            ok = bool(replies) and replies[0].ok is not None
            with stream.lock:
                if ok:
                    stream.window.query_ms.append(dt)
                else:
                    stream.window.queries_failed += 1
            if ok and payload is None:
                status.update(msgpack.unpackb(replies[0].ok.payload.to_bytes()))
            k += 1


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--rate", type=float, default=1000.0, help="targets per second (default 1000)")
    parser.add_argument("--window", type=float, default=30.0, help="seconds per line (default 30)")
    parser.add_argument("--warmup", type=int, default=1, help="windows before RSS growth is measured (default 1)")
    parser.add_argument("--recordings", type=Path, default=None, help="recording folder (default: a temporary one)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("serve", nargs="*", help="options for endo-ik serve, after --")
    args = parser.parse_args()
    inst = Instrument.default()
    poses = walk(inst, WALK, args.seed)
    tmp = tempfile.TemporaryDirectory()
    folder = args.recordings or Path(tmp.name) / "recordings"
    svc = harness.start(folder, "--log-level", "warning", *args.serve, flush_seconds=1.0,
                        log_path=Path(tmp.name) / "service.log")
    print(f"soak: {args.minutes:g} min at {args.rate:g} Hz, windows of {args.window:g} s, service pid {svc.proc.pid}, "
          f"recordings {folder}", flush=True)
    print("| window | t s | RSS MiB | target→result p50 ms | p99 ms | p99.9 ms | max ms | sent | answered | dropped | "
          "CPU µs/target | outside Zenoh | queries | query p50 ms | p99 ms | recording MiB | recording |", flush=True)
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|", flush=True)
    code = 0
    rows = []
    status: dict = {}
    stop = threading.Event()
    try:
        with zenoh.open(harness.client_config(svc.port)) as session:
            stream = Stream(session, poses, args.rate)
            time.sleep(0.5)
            q_thread = threading.Thread(target=querier, args=(svc.port, stream, poses, status, stop), daemon=True)
            s_thread = threading.Thread(target=stream.run, daemon=True)
            began = time.monotonic()
            s_thread.start()
            q_thread.start()
            n_windows = max(1, round(args.minutes * 60 / args.window))
            dropped_before = 0
            cpu_before = thread_cpu_s(svc.proc.pid)
            for i in range(n_windows):
                time.sleep(max(0.0, began + (i + 1) * args.window - time.monotonic()))
                w = stream.take()
                cpu_now = thread_cpu_s(svc.proc.pid)
                cpu = {k: cpu_now[k] - cpu_before[k] for k in cpu_now}
                cpu_before = cpu_now
                if svc.proc.poll() is not None:
                    print(f"service exited with {svc.proc.returncode}", flush=True)
                    code = 1
                    break
                rss = svc.rss_mib()
                dropped = int(status.get("dropped", 0))
                recording = status.get("recording") or {}
                rec_ok = recording.get("ok", True)
                row = {"window": i + 1, "t": round(time.monotonic() - began), "rss": rss,
                       "p50": pct(w.latency_ms, 50), "p99": pct(w.latency_ms, 99), "p999": pct(w.latency_ms, 99.9),
                       "cpu_us": 1e6 * (cpu["zenoh"] + cpu["service"]) / max(w.sent, 1),
                       "cpu_own_us": 1e6 * cpu["service"] / max(w.sent, 1),
                       "max": max(w.latency_ms) if w.latency_ms else float("nan"), "sent": w.sent,
                       "answered": w.answered, "dropped": dropped - dropped_before, "queries": len(w.query_ms),
                       "queries_failed": w.queries_failed, "q50": pct(w.query_ms, 50), "q99": pct(w.query_ms, 99),
                       "rec_mib": folder_bytes(folder) / 2**20, "rec_ok": rec_ok}
                dropped_before = dropped
                rows.append(row)
                print(f"| {row['window']} | {row['t']} | {rss:.1f} | {row['p50']:.2f} | {row['p99']:.2f} | "
                      f"{row['p999']:.2f} | {row['max']:.1f} | {w.sent} | {w.answered} | {row['dropped']} | "
                      f"{row['cpu_us']:.0f} | {row['cpu_own_us']:.0f} | {len(w.query_ms)}"
                      f"{f' ({w.queries_failed} failed)' if w.queries_failed else ''} | {row['q50']:.2f} | "
                      f"{row['q99']:.2f} | {row['rec_mib']:.1f} | {'ok' if rec_ok else 'FAILING'} |", flush=True)
                if w.queries_failed or not rec_ok:
                    code = 1
            stream.stop.set()
            stop.set()
            s_thread.join(timeout=5)
            q_thread.join(timeout=15)
            late = stream.late
    finally:
        stop.set()
        seconds = harness.stop(svc)
        exit_code = svc.proc.returncode
        tmp_log = svc.log()
        if args.recordings is None:
            tmp.cleanup()
    if exit_code != 0:
        code = 1
    after = rows[args.warmup - 1:] if len(rows) > args.warmup else rows
    if rows:
        sent = sum(r["sent"] for r in rows)
        answered = sum(r["answered"] for r in rows)
        dropped = sum(r["dropped"] for r in rows)
        p99s = [r["p99"] for r in rows[args.warmup:]] or [r["p99"] for r in rows]
        p50s = [r["p50"] for r in rows[args.warmup:]] or [r["p50"] for r in rows]
        growth = max(r["rss"] for r in after) - after[0]["rss"]
        minutes = rows[-1]["t"] / 60
        rec = rows[-1]["rec_mib"]
        print(f"\nsummary: {minutes:.1f} min, {sent} targets sent ({sent / max(rows[-1]['t'], 1):.0f}/s; {late} puts "
              f"behind schedule), {answered} answered ({100 * answered / max(sent, 1):.2f} %), {dropped} dropped by "
              f"conflation (service's count)")
        print(f"RSS {rows[0]['rss']:.1f} MiB after window 1, {after[0]['rss']:.1f} after warm-up (window "
              f"{args.warmup}), {rows[-1]['rss']:.1f} at the end: growth after warm-up {growth:.1f} MiB (max over "
              f"windows − warm-up)")
        p999s = [r["p999"] for r in rows[args.warmup:]] or [r["p999"] for r in rows]
        maxes = [r["max"] for r in rows[args.warmup:]] or [r["max"] for r in rows]
        print(f"target→result p50 {min(p50s):.2f}–{max(p50s):.2f} ms, p99 {min(p99s):.2f}–{max(p99s):.2f} ms, p99.9 "
              f"{min(p999s):.2f}–{max(p999s):.2f} ms, max {min(maxes):.1f}–{max(maxes):.1f} ms over windows after "
              f"warm-up; dropped per window {min(r['dropped'] for r in rows)}–{max(r['dropped'] for r in rows)}; "
              f"service CPU per target {min(r['cpu_us'] for r in rows):.0f}–{max(r['cpu_us'] for r in rows):.0f} µs "
              f"(outside Zenoh's threads {min(r['cpu_own_us'] for r in rows):.0f}–"
              f"{max(r['cpu_own_us'] for r in rows):.0f}); queries answered {sum(r['queries'] for r in rows)}, failed "
              f"{sum(r['queries_failed'] for r in rows)}")
        print(f"recording {rec:.1f} MiB, {rec * 2**20 / max(sent, 1):.0f} B per target sent, "
              f"{rec * 60 / max(minutes, 1e-9):.0f} MiB an hour at this rate")
    print(f"service stopped in {seconds:.2f} s, exit code {exit_code}")
    lines = tmp_log.splitlines()
    first = next((k for k, line in enumerate(lines) if " ERROR " in line or " WARNING " in line), None)
    if first is not None:
        print(f"service log ({sum(' ERROR ' in line for line in lines)} errors), from its first warning:\n"
              + "\n".join(lines[first:first + 30]))
    return code


if __name__ == "__main__":
    sys.exit(main())
