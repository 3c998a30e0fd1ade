"""The Zenoh node: per instrument, its keys, its two workers and conflation; the rules are the handler's.

Each request goes to :class:`~service.edge.handler.RequestHandler`, which returns an ``Outcome``; the node
applies it (state, counters), publishes its joint commands then its result (and replies to a query),
then writes its records: what reaches the robot goes first, the recording after.

Threads, per instrument: the **target worker** blocks in Zenoh's own FIFO channel of the target
subscriber (no Python runs on Zenoh's threads for a target, and no hand-off in between: cheaper than
a callback that wakes a worker, experiments/results/design_measurements.md); when it wakes it takes every target
waiting and solves only the newest (conflation: each older one is recorded with its drop, once the
newest is answered). The **query worker** answers ``solve`` queries from a bounded queue filled by their
callback; ``status`` is answered in its callback from a reply cached until the counters change. A lock lets
one solve run at a time, so commands of two requests never interleave, and a waiting query goes before the
next target. Every handler catches, records
and answers its errors and goes on (a worker that must not die).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from service.edge.config import KEY_KINDS, InstrumentSettings
from service.edge.counters import Count, Counters, Tally
from service.edge.foxglove import LiveViz, VizJob
from service.edge.handler import InstrumentState, Outcome, RequestHandler, conflate
from service.edge.messages import status_body
from service.edge.recorder import MESSAGE_ENCODING, Recorder
from service.edge.thread_names import QUERIES, TARGETS, named
from service.edge.wire import (
    ENCODING,
    ENCODINGS,
    JSON,
    MAX_PAYLOAD_BYTES,
    MSGPACK,
    WireError,
    Workspace,
    decode_joint_state,
    json_bytes,
    pack,
    wire_format,
)
from service.solvers.policy import PolicySolver

log = logging.getLogger("endo_ik.node")
MAX_PENDING_QUERIES = 64
TARGET_CHANNEL = 4096  # targets Zenoh holds for the worker, drained at each wake; if full, Zenoh's reception waits


@dataclass
class _Pending:
    sequence: int
    payload: bytes
    received_ns: int
    source: str  # "target" | "solve"
    query: zenoh.Query | None = None
    recorded: bool = False  # the request's bytes are in the recording
    encoding: str = MSGPACK  # how it is read, answered and recorded: MSGPACK or JSON (wire.wire_format)

    def reply_of(self, body: dict[str, Any], data: bytes | None = None) -> tuple[bytes, str]:
        """A reply's bytes and Zenoh encoding in the request's format (``data``: ``body`` packed already)."""
        return _reply_in(self.encoding, body, data)


def _reply_in(fmt: str, body: dict[str, Any], data: bytes | None = None) -> tuple[bytes, str]:
    """A reply's bytes and Zenoh encoding in format ``fmt`` (JSON or msgpack; ``data``: ``body`` packed already)."""
    if fmt == JSON:
        return json_bytes(body), ENCODINGS[JSON]
    return (data if data is not None else pack(body)), ENCODING


def _format_of(payload: bytes, encoding: Any) -> str:
    return wire_format(payload, str(encoding) if encoding is not None else None)


class InstrumentNode:
    """One instrument's keys, state and workers. Start with :meth:`start`, stop with :meth:`close`."""

    def __init__(
        self, settings: InstrumentSettings, solver: PolicySolver, session: zenoh.Session, prefix: str,
        recorder: Recorder, sequence: _Sequence, viz: LiveViz | None = None,
        acceptance: Mapping[str, Any] | None = None,
    ) -> None:
        self.settings, self.solver, self.session, self.recorder = settings, solver, session, recorder
        self.acceptance = acceptance  # how its model was accepted (status)
        self.viz = viz
        self.name = settings.name
        self.instrument = solver.instrument
        self.handler = RequestHandler(solver, settings, Workspace.of(self.instrument),
                                      require_recording=recorder.config.require_recording)
        self.keys = {k: f"{prefix}/{self.name}/{k}" for k in KEY_KINDS}
        self._recording_token: Any = None  # the …/recording liveliness token, there while recording works
        self._sequence = sequence
        self._cv = threading.Condition()  # guards the query queue, the stop flag and the state
        self._busy = threading.Lock()  # one solve at a time, across both workers
        self._queries: deque[_Pending] = deque()  # solves
        self._status_version = 0  # counts every change of the counters: the cached status reply's key
        self._status_cache: tuple[tuple[int, int, str], tuple[bytes, str]] | None = None
        self._stop = False
        # the joint states' speed bound counts from the start, from the home the handler resolved
        self._state = InstrumentState.home(self.handler.settings, self.handler.clock.perf_ns())
        self._tally = Tally()
        self._entities: list[Any] = []
        self._workers = [threading.Thread(target=named(TARGETS, self._run_targets), name=f"targets-{self.name}",
                                          daemon=True),
                         threading.Thread(target=named(QUERIES, self._run_queries), name=f"queries-{self.name}",
                                          daemon=True)]

    @property
    def counters(self) -> Counters:
        """The totals since start (the ``…/status`` payload)."""
        return self._tally.totals

    @property
    def state(self) -> InstrumentState:
        with self._cv:
            return self._state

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
        self.watch_recording()
        log.info("%s: serving %s (model %s)", self.name, f"{self.keys['target']}, {self.keys['solve']}",
                 self.solver.model_id)
        return self

    def watch_recording(self) -> None:
        """The ``…/recording`` liveliness token follows the recorder's state: declared while it records,
        undeclared while it fails (the service's loop calls this every 0.2 s)."""
        ok = self.recorder.state.ok
        if ok and self._recording_token is None:
            self._recording_token = self.session.liveliness().declare_token(self.keys["recording"])
        elif not ok and self._recording_token is not None:
            token, self._recording_token = self._recording_token, None
            token.undeclare()

    def _on_solve(self, query: zenoh.Query) -> None:
        try:
            size = len(query.payload) if query.payload is not None else 0
            if size > MAX_PAYLOAD_BYTES:  # refused before a byte is copied or queued: memory stays bounded
                self._refuse_oversized(query, size)
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            item = _Pending(self._sequence.next(), payload, time.time_ns(), "solve", query,
                            encoding=_format_of(payload, query.encoding))
            self._enqueue_query(item)
        except Exception:
            log.exception("%s: solve callback failed", self.name)

    def _refuse_oversized(self, query: zenoh.Query, size: int) -> None:
        """A query too large to read: answered at once, recorded with its size (not its bytes), counted."""
        item = _Pending(self._sequence.next(), b"", time.time_ns(), "solve", query)
        outcome = self.handler.reject(b"", WireError("payload", f"{size} bytes, at most {MAX_PAYLOAD_BYTES} "
                                                                "accepted"), self.keys["solve"])
        assert outcome.result is not None
        with query:
            query.reply_err(outcome.result.data, encoding=ENCODING)
        self._count(outcome.count)
        self._record(item, outcome)

    def _on_ping(self, query: zenoh.Query) -> None:
        """Echo at once, in Zenoh's thread: the bare round trip that latency is compared against."""
        try:
            with query:
                query.reply(self.keys["ping"], query.payload.to_bytes() if query.payload is not None else b"")
        except Exception:
            log.exception("%s: ping failed", self.name)

    def _on_status(self, query: zenoh.Query) -> None:
        """Answered in JSON when asked (``…/status?format=json``, or a JSON payload such as ``{}``), else msgpack.

        Answered at once, in Zenoh's thread, from a reply made once per change of the counters or of the recording's
        health (:meth:`_status_reply`): a status query waits behind no solve, and a flood of them costs each one a
        callback and a reply, never a queue slot a target or a solve needs."""
        try:
            with query:
                size = len(query.payload) if query.payload is not None else 0
                payload = query.payload.to_bytes() if query.payload is not None and size <= MAX_PAYLOAD_BYTES else b""
                asked = query.parameters.get("format")
                fmt = asked if asked in (JSON, MSGPACK) else (
                    _format_of(payload, query.encoding) if payload else MSGPACK)
                data, encoding = self._status_reply(fmt)
                query.reply(self.keys["status"], data, encoding=encoding)
        except Exception:
            log.exception("%s: status callback failed", self.name)

    def _count(self, count: Count) -> None:
        self._tally.add(count)
        self._status_version += 1

    def _status_reply(self, fmt: str) -> tuple[bytes, str]:
        """The status reply in ``fmt``, made anew only when the counters or the recording's health changed."""
        recording = self.recorder.state  # replaced as a whole when it changes
        key = (self._status_version, id(recording), fmt)
        cached = self._status_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        reply = _reply_in(fmt, status_body(self.name, self.solver.model_id, self._tally.as_dict(), recording.as_dict(),
                                            self.acceptance))
        self._status_cache = (key, reply)
        return reply

    def _enqueue_query(self, item: _Pending) -> None:
        with self._cv:
            if len(self._queries) >= MAX_PENDING_QUERIES:
                assert item.query is not None
                outcome = self.handler.busy(self.keys[item.source],
                                            f"busy: {MAX_PENDING_QUERIES} queries already waiting on {self.name}")
                assert outcome.result is not None
                data, encoding = item.reply_of(outcome.result.body, outcome.result.data)
                item.query.reply_err(data, encoding=encoding)
                item.query.drop()
                self._count(outcome.count)
                self._record(item, outcome)
                return
            self._queries.append(item)
            self._cv.notify()

    def _on_joint_state(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            q = decode_joint_state(payload, self.instrument, str(sample.encoding))
            with self._cv:
                self._state = self.handler.accept_joint_state(q, self._state)  # refuses a jump: WireError
        except WireError as err:
            item = _Pending(self._sequence.next(), payload, time.time_ns(), "joint_state")
            outcome = self.handler.refuse_joint_state(payload, err, self.keys["joint_state"])
            self._count(outcome.count)
            self._write(item, outcome)
            log.warning("%s: joint_state refused: %s", self.name, err)
        except Exception:
            log.exception("%s: joint_state callback failed", self.name)

    # -- workers ----------------------------------------------------------------------------------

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
        taken_ns = time.perf_counter_ns()
        waiting = [first]
        try:
            while (more := channel.try_recv()) is not None:
                waiting.append(more)
        except zenoh.ZError:  # "empty and closed": undeclared meanwhile (closing); what was taken is handled below
            pass
        now = time.time_ns()  # when the worker took them from Zenoh's channel
        items = [_Pending(self._sequence.next(), b, now, "target", encoding=_format_of(b, s.encoding))
                 for s, b in ((s, s.payload.to_bytes()) for s in waiting)]
        stopping = self._stop
        if self._queries or stopping:  # a waiting query goes first (read unlocked: appended under the lock)
            with self._cv:
                while self._queries and not self._stop:
                    self._cv.wait(0.05)
                stopping = self._stop
        if stopping:  # received but never solved: their bytes are kept all the same
            for item in items:
                self._record_request(item)
            return
        if len(items) == 1:  # the common case in a stream the worker keeps up with: nothing to conflate
            with self._busy:
                self._serve(items[0])
            self._busy_for(taken_ns)
            return
        by_sequence = {item.sequence: item for item in items}
        batch = conflate(list(by_sequence), self._tally.dropped())  # only this worker drops: no race on the total
        self._count(batch.count)  # counted now (status sees them), recorded once the newest is answered
        with self._busy:
            self._serve(by_sequence[batch.newest])
        for sequence, record in batch.dropped:
            self._record_request(by_sequence[sequence])
            self.recorder.write(self.name, record.kind, record.data, sequence)
        self._busy_for(taken_ns)

    def _busy_for(self, taken_ns: int) -> None:
        """The time since a worker took a request (``perf_counter_ns``), counted (``…/status``: ``busy_us_*``)."""
        self._tally.busy((time.perf_counter_ns() - taken_ns) / 1e3)
        self._status_version += 1

    def _run_queries(self) -> None:
        while True:
            with self._cv:
                while not self._stop and not self._queries:
                    self._cv.wait()
                if self._stop:
                    return
                item = self._queries[0]
            taken_ns = time.perf_counter_ns()
            with self._busy:
                self._serve(item)
            self._busy_for(taken_ns)
            with self._cv:
                self._queries.popleft()
                self._cv.notify_all()

    def _serve(self, item: _Pending) -> None:
        try:
            self._handle(item)
        except Exception as exc:  # never let one request end a worker
            log.exception("%s: request %d failed", self.name, item.sequence)
            self._record_request(item)
            if item.query is not None:
                rejection = self.handler.rejection(f"internal error: {exc}")
                data, encoding = item.reply_of(rejection.body, rejection.data)
                item.query.reply_err(data, encoding=encoding)
        finally:
            if item.query is not None:
                item.query.drop()

    def _handle(self, item: _Pending) -> None:
        with self._cv:
            state = self._state
        try:
            outcome = self.handler.answer(item.payload, item.source, self.keys[item.source], item.received_ns, state,
                                          self.recorder.state, encoding=item.encoding)
        except Exception:
            self._count(Count(requests=1))  # a request all the same; _serve answers the error
            raise
        if outcome.commanded_q is not None:
            with self._cv:
                self._state = self._state.with_command(outcome.commanded_q)
        self._count(outcome.count)  # before the result goes out: a status query after it sees this request
        self._send(item, outcome)
        if outcome.alarm is not None:
            log.error("%s: request %d %s", self.name, item.sequence, outcome.alarm)
        if self.viz is not None and outcome.commands:
            self.viz.submit(VizJob(self.name, item.sequence, outcome.target2base, outcome.request_id, outcome.sent))
        # Recorded once everything is sent, off the path to the robot; all in this request's sequence.
        self._record(item, outcome)

    def _send(self, item: _Pending, outcome: Outcome) -> None:
        """The joint commands, in order, then the result; to a query, the result as its reply."""
        for command in outcome.commands:
            self._pub_joints.put(command.data)
        assert outcome.result is not None
        data = outcome.result.data
        self._pub_result.put(data)
        if item.query is not None:  # in the query's own format (published: msgpack, for every subscriber)
            reply, encoding = item.reply_of(outcome.result.body, data)
            if outcome.ok:
                item.query.reply(self.keys["solve"], reply, encoding=encoding)
            else:
                item.query.reply_err(reply, encoding=encoding)

    # -- recording --------------------------------------------------------------------------------

    def _record(self, item: _Pending, outcome: Outcome) -> None:
        """The request's bytes (once), then the outcome's records: one hand-over to the recorder."""
        head = [] if item.recorded else [self._request_record(item)]
        item.recorded = True
        self._write(item, outcome, head)

    def _write(self, item: _Pending, outcome: Outcome, head: list[Any] | None = None) -> None:
        """The outcome's records, after ``head`` (records already made), in one hand-over to the recorder."""
        sequence = item.sequence
        self.recorder.write_request(self.name, [*(head or ()), *((record.kind, record.data, sequence, None, None,
                                                                  MESSAGE_ENCODING) for record in outcome.records)])

    @staticmethod
    def _request_record(item: _Pending) -> tuple[str, bytes, int, str | None, int | None, str]:
        """The request's exact bytes as a record (``request`` channel of its format, ``source`` target|solve)."""
        return ("request", item.payload, item.sequence, item.source, item.received_ns, item.encoding)

    def _record_request(self, item: _Pending) -> None:
        """The request's exact bytes, once (``request`` channel of its format, ``source`` target|solve)."""
        if not item.recorded:
            item.recorded = True
            self.recorder.write_request(self.name, [self._request_record(item)])

    def take_window(self) -> Counters:
        """The counters since the last call (for periodic log summaries)."""
        return self._tally.take_window()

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
        if self._recording_token is not None:
            self._entities.append(self._recording_token)
            self._recording_token = None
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
                rejection = self.handler.rejection("service stopping")
                data, encoding = item.reply_of(rejection.body, rejection.data)
                item.query.reply_err(data, encoding=encoding)
                item.query.drop()


class _Sequence:
    """Service-wide request numbers (the MCAP ``sequence`` linking a request's records)."""

    def __init__(self) -> None:
        self._n = 0
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            self._n += 1
            return self._n
