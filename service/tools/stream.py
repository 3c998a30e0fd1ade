"""A target stream at a fixed rate, as a haptic master sends it, and the bare Zenoh echo it is compared with.

``endo-ik bench service --rate HZ`` and ``scripts/soak.py`` measure with it. One client session puts targets on
``…/target`` at the rate (each a msgpack ``TargetPose`` with an integer id, packed before the stream starts) and
takes every sample on the answer key in a callback, timing it by id: target put → IKResult received. The same
client, in the same run, streams the same payloads through :func:`echo` (``python -m service.tools.stream echo``):
a separate Python process, a Zenoh peer listening on its own loopback port, whose subscriber republishes each
payload, the least any Python service on Zenoh can do per target. The client cost (packing, unpacking the id)
is the same on both sides.

The path: smooth motions of the instrument, sums of slow sines in joint space inside the limits
(:func:`smooth_path`), so every target is reachable and near the last.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from service.core.kinematics import Array, Instrument
from service.edge import thread_names
from service.edge.node import TARGET_CHANNEL
from service.edge.wire import ENCODING, pack, pose_fields
from service.edge.zenoh_config import client_config, zenoh_config

ECHO_IN, ECHO_OUT = "endo_ik_echo/in", "endo_ik_echo/out"
_TICKS = os.sysconf("SC_CLK_TCK")
_ZENOH_THREAD = re.compile(r"(acc|tx|rx|net|app)-\d+$")
_SERVICE_THREADS = {thread_names.TARGETS: "targets", thread_names.RECORDER: "recorder"}


def smooth_path(inst: Instrument, n: int, rate_hz: float, seed: int = 0) -> Array:
    """``(n, J)`` joint vectors at ``rate_hz``: per joint three sines of 0.05–0.4 Hz about the range's middle,
    together within 80 % of the range (mm, rad)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None] / rate_hz
    middle, half = (inst.lower + inst.upper) / 2, (inst.upper - inst.lower) / 2
    q = np.repeat(middle[None, :], n, axis=0)
    for _ in range(3):
        f = rng.uniform(0.05, 0.4, size=inst.dof)
        phase = rng.uniform(0, 2 * np.pi, size=inst.dof)
        q += 0.8 / 3 * half * np.sin(2 * np.pi * f * t + phase)
    return inst.clamp(q)


def target_payloads(inst: Instrument, path: Array, first_id: int = 0) -> list[bytes]:
    """Each joint vector's tip as a msgpack ``TargetPose`` (id ``first_id + k``)."""
    return [pack({"id": first_id + k, **pose_fields(inst.fk(q))}) for k, q in enumerate(path)]


def _stat(path: Path) -> tuple[str, float]:
    """The name and the user plus system CPU seconds of one ``/proc`` ``stat`` file (utime and stime, fields 14
    and 15; the name, in parentheses, may hold spaces). :raises OSError: when it is gone."""
    head, rest = path.read_text().rsplit(")", 1)
    fields = rest.split()
    return head.split("(", 1)[1], (int(fields[11]) + int(fields[12])) / _TICKS


def thread_cpu_s(pid: int) -> dict[str, float]:
    """User plus system CPU seconds of process ``pid`` so far: ``zenoh`` (the Zenoh runtime's own threads, named
    ``acc-N``, ``tx-N``, ``rx-N``, ``net-N``, ``app-N``: links, routing, I/O) and ``service`` (every other thread:
    those that run Python, the workers, callbacks and the recorder), and of ``service`` the part of the target
    workers (``targets``) and of the recorder's writer (``recorder``), by the names the service gives its threads
    (:mod:`service.edge.thread_names`; 0 for a process that gives none); ``/proc/PID/task``."""
    out = {"zenoh": 0.0, "service": 0.0, "targets": 0.0, "recorder": 0.0}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return dict.fromkeys(out, float("nan"))
    for task in tasks:
        try:
            name, seconds = _stat(task / "stat")
        except OSError:  # ended meanwhile
            continue
        out["zenoh" if _ZENOH_THREAD.match(name) else "service"] += seconds
        part = _SERVICE_THREADS.get(name)
        if part is not None:
            out[part] += seconds
    return out


def process_cpu_s(pid: int) -> float:
    """User plus system CPU seconds of process ``pid`` so far, its ended threads' too (``/proc/PID/stat``; NaN
    where there is none)."""
    try:
        return _stat(Path(f"/proc/{pid}/stat"))[1]
    except OSError:
        return float("nan")


@dataclass(frozen=True)
class StreamRun:
    """One stream's timings. :param sent_ns: ``(n,)`` when each target was put (``perf_counter_ns``).
    :param received_ns: ``(n,)`` when its answer arrived, 0 where none did. :param cpu_s: the answering
    process's CPU from the first put to the last answer (NaN when not measured). :param seconds: the stream's wall
    time.
    :param late: puts more than one period behind their schedule (the client's own lag).
    :param cpu_parts_s: that CPU in the parts of :func:`thread_cpu_s` (``zenoh``, ``service``, ``targets``,
        ``recorder``)."""

    sent_ns: np.ndarray
    received_ns: np.ndarray
    cpu_s: float
    seconds: float
    late: int
    cpu_parts_s: dict[str, float] = field(default_factory=dict)

    @property
    def answered(self) -> int:
        return int(np.count_nonzero(self.received_ns))

    def summary(self) -> dict[str, Any]:
        """p50, p99, p99.9 and max of target → answer (µs) over the answered, the counts, the CPU per target."""
        got = self.received_ns > 0
        latency = (self.received_ns[got] - self.sent_ns[got]) / 1e3
        n = len(self.sent_ns)
        out: dict[str, Any] = {"sent": n, "answered": self.answered, "unanswered": n - self.answered,
                               "unanswered_pct": 100 * (n - self.answered) / max(n, 1), "seconds": self.seconds,
                               "rate_hz": n / max(self.seconds, 1e-9), "late_puts": self.late,
                               "cpu_us_per_target": 1e6 * self.cpu_s / max(n, 1)}
        for part, seconds in self.cpu_parts_s.items():
            out[f"cpu_us_per_target_{part}"] = 1e6 * seconds / max(n, 1)
        for name, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9)):
            out[name] = float(np.percentile(latency, q)) if latency.size else float("nan")
        out["max"] = float(latency.max()) if latency.size else float("nan")
        return out


def _matching(publisher: zenoh.Publisher) -> bool:
    """Whether ``publisher`` has a subscriber (its ``matching_status``, read anew: a MatchingStatus, though zenoh's
    stubs say bool)."""
    status: Any = publisher.matching_status
    return bool(status.matching)


def stream(session: zenoh.Session, put_key: str, answer_key: str, payloads: list[bytes], rate_hz: float,
           pid: int | None = None, settle_s: float = 0.5, first_id: int = 0, ready_s: float = 10.0) -> StreamRun:
    """Put ``payloads`` on ``put_key`` at ``rate_hz`` and time each answer on ``answer_key`` by its id
    (``first_id + k``; an answer is a msgpack map with ``id``). ``pid``: the answering process, for its CPU.

    Starts once the put key has a subscriber (at most ``ready_s``); after the last put, waits for the last answers
    until every target is answered or none came for ``settle_s`` (at most ``ready_s``), then reads the CPU."""
    n = len(payloads)
    sent = np.zeros(n, dtype=np.int64)
    received = np.zeros(n, dtype=np.int64)

    last_answer = [0.0]  # time.monotonic() of the latest answer

    def on_answer(sample: zenoh.Sample) -> None:
        now = time.perf_counter_ns()
        rid = msgpack.unpackb(sample.payload.to_bytes()).get("id")
        if isinstance(rid, int) and 0 <= rid - first_id < n and not received[rid - first_id]:
            received[rid - first_id] = now
            last_answer[0] = time.monotonic()

    sub = session.declare_subscriber(answer_key, on_answer)
    pub = session.declare_publisher(put_key, encoding=ENCODING)
    try:
        ready = time.monotonic() + ready_s
        while not _matching(pub) and time.monotonic() < ready:  # the answerer subscribes
            time.sleep(0.02)
        time.sleep(0.3)  # and our subscriber's declaration reaches it
        period = 1.0 / rate_hz
        late = 0
        cpu0 = process_cpu_s(pid) if pid is not None else float("nan")
        parts0 = thread_cpu_s(pid) if pid is not None else {}
        t0 = time.perf_counter()
        for k, payload in enumerate(payloads):
            wait = t0 + k * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            elif -wait > period:
                late += 1
            sent[k] = time.perf_counter_ns()
            pub.put(payload)
        seconds = time.perf_counter() - t0
        last_answer[0] = max(last_answer[0], time.monotonic())
        until = time.monotonic() + ready_s
        while (np.count_nonzero(received) < n and time.monotonic() < until
               and time.monotonic() - last_answer[0] < settle_s):
            time.sleep(0.02)
        cpu = process_cpu_s(pid) - cpu0 if pid is not None else float("nan")
        parts = {k: v - parts0[k] for k, v in thread_cpu_s(pid).items()} if pid is not None else {}
    finally:
        sub.undeclare()
        pub.undeclare()
    return StreamRun(sent, received.copy(), cpu, seconds, late, parts)


@dataclass
class EchoProcess:
    proc: subprocess.Popen
    endpoint: str

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def start_echo(port: int, timeout_s: float = 30.0, conflate: bool = False) -> EchoProcess:
    """:func:`echo` as its own process on ``tcp/127.0.0.1:port`` (``conflate``: as :func:`echo` says), ready (it
    answered) when this returns."""
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "service.tools.stream", "echo", endpoint,
                             *(("--conflate",) if conflate else ())],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    echo = EchoProcess(proc, endpoint)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            said = proc.stderr.read().decode() if proc.stderr else ""
            raise RuntimeError(f"the echo exited with {proc.returncode}: {said}")
        try:
            with zenoh.open(client_config(endpoint)) as session:
                if any(r.ok is not None for r in session.get(f"{ECHO_IN}/ready", timeout=1.0)):
                    return echo
        except zenoh.ZError:
            pass
        time.sleep(0.1)
    echo.stop()
    raise RuntimeError(f"the echo did not answer on {endpoint} within {timeout_s} s")


def echo(endpoint: str, conflate: bool = False) -> None:
    """A bare Zenoh echo: a peer listening on ``endpoint`` whose subscriber on :data:`ECHO_IN` republishes each
    payload on :data:`ECHO_OUT`, until terminated.

    ``conflate``: the service's hand-over instead of a callback, and nothing else: the payloads wait in Zenoh's FIFO
    channel (the service's size), one worker thread (named as the service's target worker) takes all that wait at
    each wake and republishes only the newest, as the service solves only the newest waiting target. What it leaves
    unanswered is what conflation alone drops on the machine, with no work per target."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(zenoh_config("peer", listen=(endpoint,))) as session:
        pub = session.declare_publisher(ECHO_OUT, encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK)
        if conflate:
            sub = session.declare_subscriber(ECHO_IN, zenoh.handlers.FifoChannel(TARGET_CHANNEL))
            newest = thread_names.named(thread_names.TARGETS, lambda: _newest(sub.handler, pub))
            worker = threading.Thread(target=newest, daemon=True)
            worker.start()
        else:
            session.declare_subscriber(ECHO_IN, lambda sample: pub.put(sample.payload.to_bytes()))
        session.declare_queryable(f"{ECHO_IN}/ready", lambda query: query.reply(query.key_expr, b"ready"))
        while not stop.wait(0.2):
            pass
        if conflate:
            sub.undeclare()  # ends the worker's wait
            worker.join(timeout=5)


def _newest(channel: Any, pub: zenoh.Publisher) -> None:
    """Until the channel closes: take every payload that waits in ``channel`` and put only the newest on ``pub``."""
    while True:
        try:
            sample = channel.recv()
            while (more := channel.try_recv()) is not None:
                sample = more
        except zenoh.ZError:  # the subscriber is undeclared: closing
            return
        pub.put(sample.payload.to_bytes())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the bare Zenoh echo of endo-ik bench service --rate")
    parser.add_argument("role", choices=("echo",))
    parser.add_argument("endpoint")
    parser.add_argument("--conflate", action="store_true", help="republish only the newest of the payloads that wait")
    args = parser.parse_args(argv)
    echo(args.endpoint, args.conflate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
