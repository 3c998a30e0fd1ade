"""The Zenoh node: per instrument, targets and queries in, joint commands and results out, all recorded.

Threads, per instrument: the **target worker** blocks in Zenoh's own FIFO channel of the target
subscriber (no Python runs on Zenoh's threads for a target, and no hand-off in between: measured
−30 µs a request against a callback that wakes a worker); when it wakes it takes every target
waiting and solves only the newest (conflation: each older one is recorded with its drop, once the
newest is answered). The **query worker** answers ``solve`` and ``status`` queries from a bounded
queue filled by their callbacks. A lock lets one solve run at a time, so commands of two requests
never interleave, and a waiting query goes before the next target. Every handler catches, records
and answers its errors and goes on (a worker that must not die).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from service.edge.config import InstrumentSettings
from service.edge.foxglove import LiveViz, VizJob
from service.edge.recorder import Recorder
from service.edge.wire import (
    ENCODING,
    TargetRequest,
    WireError,
    Workspace,
    decode_joint_state,
    decode_target,
    floats,
    pack,
    request_id_of,
    unpack,
)
from service.solvers.policy import PolicySolver
from service.solvers.result import SolveResult, Tolerance

log = logging.getLogger("endo_ik.node")
MAX_PENDING_QUERIES = 64
TARGET_CHANNEL = 4096  # targets Zenoh holds for the worker, drained at each wake; if full, Zenoh's reception waits


@dataclass
class Counters:
    requests: int = 0
    reached: int = 0
    unreachable: int = 0
    failed: int = 0
    rejected: int = 0
    dropped: int = 0
    commands: int = 0
    solve_us: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        times = np.array(self.solve_us) if self.solve_us else np.zeros(1)
        return {
            "requests": self.requests, "reached": self.reached, "unreachable": self.unreachable, "failed": self.failed,
            "rejected": self.rejected, "dropped": self.dropped, "commands": self.commands,
            "solve_us_p50": float(np.percentile(times, 50)), "solve_us_p99": float(np.percentile(times, 99)),
        }


@dataclass
class _Pending:
    sequence: int
    payload: bytes
    received_ns: int
    source: str  # "target" | "solve" | "status"
    query: zenoh.Query | None = None
    recorded: bool = False  # the request's bytes are in the recording


class InstrumentNode:
    """One instrument's keys, state and worker. Start with :meth:`start`, stop with :meth:`close`."""

    def __init__(
        self, settings: InstrumentSettings, solver: PolicySolver, session: zenoh.Session, prefix: str,
        recorder: Recorder, sequence: _Sequence, viz: LiveViz | None = None,
    ) -> None:
        self.settings, self.solver, self.session, self.recorder = settings, solver, session, recorder
        self.viz = viz
        self.name = settings.name
        self.instrument = solver.instrument
        self.workspace = Workspace.of(self.instrument)
        self.keys = {k: f"{prefix}/{self.name}/{k}" for k in
                     ("target", "solve", "joints", "result", "joint_state", "alive", "status", "ping")}
        self._sequence = sequence
        self._cv = threading.Condition()
        self._busy = threading.Lock()  # one solve at a time, across both workers
        self._queries: deque[_Pending] = deque()
        self._stop = False
        self.last_commanded = np.array(settings.home_q, dtype=np.float64)
        self.measured: np.ndarray | None = None
        self.counters = Counters()
        self._window = Counters()
        self._entities: list[Any] = []
        self._workers = [threading.Thread(target=self._run_targets, name=f"targets-{self.name}", daemon=True),
                         threading.Thread(target=self._run_queries, name=f"queries-{self.name}", daemon=True)]

    # -- Zenoh side -------------------------------------------------------------------------------

    def start(self) -> InstrumentNode:
        s = self.session
        self._pub_joints = s.declare_publisher(self.keys["joints"], encoding=ENCODING,
                                               congestion_control=zenoh.CongestionControl.BLOCK)
        self._pub_result = s.declare_publisher(self.keys["result"], encoding=ENCODING,
                                               congestion_control=zenoh.CongestionControl.BLOCK)
        self._targets = s.declare_subscriber(self.keys["target"], zenoh.handlers.FifoChannel(TARGET_CHANNEL))
        self._entities += [
            self._pub_joints, self._pub_result, self._targets,
            s.declare_subscriber(self.keys["joint_state"], self._on_joint_state),
            s.declare_queryable(self.keys["solve"], self._on_solve),
            s.declare_queryable(self.keys["status"], self._on_status),
            s.declare_queryable(self.keys["ping"], self._on_ping),
        ]
        for worker in self._workers:
            worker.start()
        self._entities.append(s.liveliness().declare_token(self.keys["alive"]))
        log.info("%s: serving %s (model %s)", self.name, f"{self.keys['target']}, {self.keys['solve']}",
                 self.solver.model_id)
        return self

    def _on_solve(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            item = _Pending(self._sequence.next(), payload, time.time_ns(), "solve", query)
            self._enqueue_query(item)
        except Exception:
            log.exception("%s: solve callback failed", self.name)

    def _on_ping(self, query: zenoh.Query) -> None:
        """Echo at once, in Zenoh's thread: the bare round trip that latency is compared against."""
        try:
            with query:
                query.reply(self.keys["ping"], query.payload.to_bytes() if query.payload is not None else b"")
        except Exception:
            log.exception("%s: ping failed", self.name)

    def _on_status(self, query: zenoh.Query) -> None:
        self._enqueue_query(_Pending(0, b"", time.time_ns(), "status", query))

    def _enqueue_query(self, item: _Pending) -> None:
        with self._cv:
            if len(self._queries) >= MAX_PENDING_QUERIES:
                busy = f"busy: {MAX_PENDING_QUERIES} queries already waiting on {self.name}"
                assert item.query is not None
                item.query.reply_err(pack(self._rejection(None, busy)), encoding=ENCODING)
                item.query.drop()
                if item.source == "solve":
                    self._record_request(item)
                    self._record_rejected(item, None, WireError("payload", busy))
                return
            self._queries.append(item)
            self._cv.notify()

    def _on_joint_state(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            q = decode_joint_state(payload, self.instrument)
            with self._cv:
                self.measured = q
        except WireError as err:
            item = _Pending(self._sequence.next(), payload, time.time_ns(), "joint_state")
            self._record_rejected(item, None, err, key=self.keys["joint_state"], include_payload=True)
            log.warning("%s: joint_state refused: %s", self.name, err)
        except Exception:
            log.exception("%s: joint_state callback failed", self.name)

    # -- worker -----------------------------------------------------------------------------------

    def _run_targets(self) -> None:
        """Take the newest target Zenoh holds, solve it, record the ones it superseded; until closed."""
        channel = self._targets.handler
        while True:
            try:
                sample = channel.recv()
            except zenoh.ZError:  # the subscriber is undeclared: closing
                return
            try:
                self._take_targets(channel, sample)
            except Exception:  # never let a recording or counting error end the worker
                log.exception("%s: target handling failed", self.name)

    def _take_targets(self, channel: Any, first: zenoh.Sample) -> None:
        waiting = [first]
        while (more := channel.try_recv()) is not None:
            waiting.append(more)
        now = time.time_ns()  # when the worker took them from Zenoh's channel
        items = [_Pending(self._sequence.next(), s.payload.to_bytes(), now, "target") for s in waiting]
        with self._cv:  # a waiting query goes first
            while self._queries and not self._stop:
                self._cv.wait(0.05)
            stopping = self._stop
        if stopping:  # received but never solved: their bytes are kept all the same
            for item in items:
                self._record_request(item)
            return
        newest, superseded = items[-1], items[:-1]
        self.counters.dropped += len(superseded)  # counted now (status sees them), recorded once answered
        self._window.dropped += len(superseded)
        total = self.counters.dropped
        with self._busy:
            self._serve(newest)
        for k, old in enumerate(superseded):
            self._record_request(old)
            self.recorder.write(self.name, "dropped", pack({
                "superseded_by": newest.sequence, "dropped_total": total - len(superseded) + k + 1}), old.sequence)

    def _run_queries(self) -> None:
        while True:
            with self._cv:
                while not self._stop and not self._queries:
                    self._cv.wait()
                if self._stop:
                    return
                item = self._queries[0]
            if item.source == "status":
                self._serve(item)
            else:
                with self._busy:
                    self._serve(item)
            with self._cv:
                self._queries.popleft()
                self._cv.notify_all()

    def _serve(self, item: _Pending) -> None:
        try:
            self._handle(item)
        except Exception as exc:  # never let one request end a worker
            log.exception("%s: request %d failed", self.name, item.sequence)
            if item.source != "status":
                self._record_request(item)
            if item.query is not None:
                item.query.reply_err(pack(self._rejection(None, f"internal error: {exc}")), encoding=ENCODING)
        finally:
            if item.query is not None:
                item.query.drop()

    def _handle(self, item: _Pending) -> None:
        if item.source == "status":
            assert item.query is not None
            status = {"instrument": self.name, "model": self.solver.model_id, **self.counters.as_dict()}
            item.query.reply(self.keys["status"], pack(status), encoding=ENCODING)
            return
        self.counters.requests += 1
        self._window.requests += 1
        key = self.keys[item.source]
        try:
            request = decode_target(item.payload, self.instrument, self.workspace)
        except WireError as err:
            rid = _safe_id(item.payload)
            result = self._rejection(rid, str(err))
            data = pack(result)
            self._pub_result.put(data)
            if item.query is not None:
                item.query.reply_err(data, encoding=ENCODING)
            self._record_request(item)
            self._record_rejected(item, rid, err, key=key)
            self.recorder.write(self.name, "result", data, item.sequence)
            return
        records: list[tuple[str, bytes]] = []
        result = self._solve(request, item, records)
        data = pack(result)
        self._pub_result.put(data)
        if item.query is not None:
            item.query.reply(self.keys["solve"], data, encoding=ENCODING)
        # Recorded once everything is sent, off the path to the robot; all in this request's sequence.
        self._record_request(item)
        for kind, record in records:
            self.recorder.write(self.name, kind, record, item.sequence)
        self.recorder.write(self.name, "result", data, item.sequence)

    def _start_state(self, request: TargetRequest) -> tuple[np.ndarray, str]:
        if request.seed is not None:
            return request.seed, "seed"
        with self._cv:
            measured = self.measured
        if measured is not None:
            return measured, "joint_state"
        return self.last_commanded.copy(), "last_command"

    def _solve(self, request: TargetRequest, item: _Pending, records: list[tuple[str, bytes]]) -> dict[str, Any]:
        """Solve and command; the records to write (start, joint commands) are appended to ``records``."""
        q_start, source = self._start_state(request)
        tol = self.solver.tolerance
        if request.tolerance is not None:  # a bound the request leaves out stays the model's
            asked = request.tolerance
            tol = Tolerance(tol.position_mm if asked.position_mm is None else asked.position_mm,
                            tol.orientation_deg if asked.orientation_deg is None else asked.orientation_deg)
        t0 = time.perf_counter_ns()
        r = self.solver.solve(request.base2target, q_start, tolerance=tol)
        solve_us = (time.perf_counter_ns() - t0) / 1e3
        self.counters.solve_us.append(solve_us)
        self._window.solve_us.append(solve_us)
        if len(self.counters.solve_us) > 10_000:
            del self.counters.solve_us[:5_000]
        records.append(("start", pack({
            "id": request.id, "q_start": floats(q_start), "start_source": source,
            "tolerance": {"position_mm": tol.position_mm, "orientation_deg": tol.orientation_deg},
            "allow_approximate": request.allow_approximate, "source": item.source, "received_ns": item.received_ns,
        })))
        commanded = self._command(request, r, q_start, item, records)
        status = r.status
        setattr(self.counters, status, getattr(self.counters, status) + 1)
        setattr(self._window, status, getattr(self._window, status) + 1)
        message = {
            "reached": f"reached in {r.steps} steps",
            "unreachable": (f"best effort after {r.steps} steps: {r.position_error_mm:.3g} mm, "
                            f"{r.orientation_error_deg:.3g}° from the target; "
                            + ("commanded (allow_approximate)" if commanded else "not commanded")),
            "failed": "no usable solution; the instrument does not move",
        }[status]
        return {
            "id": request.id, "status": status, "q": floats(r.q), "q_start": floats(q_start), "start_source": source,
            "position_error_mm": r.position_error_mm, "orientation_error_deg": r.orientation_error_deg,
            "steps": r.steps, "commanded": commanded, "solve_time_us": solve_us, "solver": r.solver,
            "model": self.solver.model_id, "instrument": self.name, "message": message, "stamp_ns": time.time_ns(),
        }

    def _command(self, request: TargetRequest, r: SolveResult, q_start: np.ndarray, item: _Pending,
                 records: list[tuple[str, bytes]]) -> bool:
        """Publish the joint commands of a solve (their records appended); ``False`` when nothing may move."""
        if r.status == "failed" or (r.status == "unreachable" and not request.allow_approximate):
            return False
        path = r.path
        # The last line of defence: nothing non-finite or outside the limits leaves this process.
        if not np.all(self.instrument.within_limits(path)):  # within_limits is False for NaN and inf
            log.error("%s: request %d produced a path outside the limits; not commanded", self.name, item.sequence)
            return False
        pos, rot = self.solver.errors(q_start, request.base2target)
        near = pos <= self.settings.near_position_mm and rot <= self.settings.near_orientation_deg
        steps = [len(path) - 1] if near or len(path) == 1 else range(1, len(path))
        last = len(path) - 1
        rows = path.tolist()  # Python floats, one conversion for the whole path
        sent = []
        for k in steps:
            stamp = time.time_ns()
            data = pack({"id": request.id, "step": k, "q": rows[k], "final": k == last, "stamp_ns": stamp})
            self._pub_joints.put(data)
            records.append(("joints", data))
            sent.append((k, path[k], stamp))
        self.counters.commands += len(sent)
        self.last_commanded = path[-1].copy()
        if self.viz is not None:
            self.viz.submit(VizJob(self.name, item.sequence, request.base2target, request.id, sent))
        return True

    # -- helpers ----------------------------------------------------------------------------------

    def _record_request(self, item: _Pending) -> None:
        """The request's exact bytes, once (``request`` channel, ``source`` target|solve)."""
        if not item.recorded:
            item.recorded = True
            self.recorder.write(self.name, "request", item.payload, item.sequence, source=item.source,
                                log_time_ns=item.received_ns)

    def _rejection(self, rid: str | int | None, message: str) -> dict[str, Any]:
        return {
            "id": rid, "status": "rejected", "q": None, "q_start": None, "start_source": None,
            "position_error_mm": None, "orientation_error_deg": None, "steps": 0, "commanded": False,
            "solve_time_us": 0.0, "solver": self.solver.name, "model": self.solver.model_id, "instrument": self.name,
            "message": message, "stamp_ns": time.time_ns(),
        }

    def _record_rejected(self, item: _Pending, rid: str | int | None, err: WireError, key: str | None = None,
                         include_payload: bool = False) -> None:
        self.counters.rejected += 1
        self._window.rejected += 1
        record = {"id": rid, "key": key or self.keys["target"], "field": err.field, "problem": err.problem,
                  "message": str(err), "payload": item.payload.hex() if include_payload else None}
        self.recorder.write(self.name, "rejected", pack(record), item.sequence)

    def take_window(self) -> Counters:
        """The counters since the last call (for periodic log summaries)."""
        window, self._window = self._window, Counters()
        return window

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        try:
            self._targets.undeclare()  # ends the target worker's wait; what it still holds is recorded
        except Exception:
            log.debug("undeclare failed", exc_info=True)
        for worker in self._workers:
            worker.join(timeout=1.5)
        for entity in reversed(self._entities):
            if entity is self._targets:
                continue
            try:
                entity.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        with self._cv:
            pending = list(self._queries)
            self._queries.clear()
        for item in pending:
            if item.source == "solve":
                self._record_request(item)
            if item.query is not None:
                item.query.reply_err(pack(self._rejection(None, "service stopping")), encoding=ENCODING)
                item.query.drop()


def _safe_id(payload: bytes) -> str | int | None:
    try:
        return request_id_of(unpack(payload))
    except WireError:
        return None


class _Sequence:
    """Service-wide request numbers (the MCAP ``sequence`` linking a request's records)."""

    def __init__(self) -> None:
        self._n = 0
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            self._n += 1
            return self._n
