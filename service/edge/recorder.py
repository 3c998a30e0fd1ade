"""MCAP recording of everything the service receives and sends; rotation, periodic flush, crash repair.

Layout (also in the README). One file holds every instrument of a service process; each record's
MCAP ``sequence`` is the service-wide request number that links a request to its start state,
commands and result. Topics, ``message_encoding = msgpack`` (a request read as JSON: ``json``, on a channel
of its own), schemas in ``schemas/``:

=================================== ============================ ======================================
topic                               schema                       what
=================================== ============================ ======================================
``/endo_ik/<instrument>/request``   target_pose                  the request's exact bytes as received
                                                                 (valid or not); channel per key kind:
                                                                 metadata ``source`` target|solve
``/endo_ik/<instrument>/start``     record_start                 start state and settings of a solve
``/endo_ik/<instrument>/joints``    joint_command                every JointCommand, bytes as published
``/endo_ik/<instrument>/result``    ik_result                    every IKResult, bytes as published
``/endo_ik/<instrument>/rejected``  record_rejected              each refused input and its reason
``/endo_ik/<instrument>/dropped``   record_dropped               each target dropped by conflation
=================================== ============================ ======================================

A metadata record ``endo_ik`` opens each file: service version, model id and hash, instrument
description and hash, formulation, configuration (JSON strings).

Files are ``endo-ik_<UTC start>_<n>.mcap`` and rotate past ``max_bytes`` or ``max_seconds``. The records are
written by the recorder's own thread: a request's records are handed over (appended to a queue, no lock, no I/O)
by whoever makes them, and the writer takes what was handed over every :data:`HANDOFF_SECONDS` (the records of a
few requests at once: the writer's code stays in the cache for all of them), so the target worker never waits on
a chunk's compression, a flush or an fsync. Every ``flush_seconds`` the open chunk is closed and written, so a crash
loses at most about that much (plus one hand-off period);
:func:`~service.edge.mcap_files.repair` rewrites such an unfinished file as a complete one on the next start
(reading, copying and repairing MCAP files are :mod:`service.edge.mcap_files`', which replay and the Foxglove export
read through without this writer).

A recording that cannot be written is reported, held within a bound, and resumed in a new file (see
:class:`Recorder`; its health is a :class:`~service.edge.recording_state.RecordingState`); the folder is
bounded by size and age (:mod:`service.edge.retention`).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import replace
from functools import cache
from pathlib import Path
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from service.edge import retention
from service.edge.config import RecorderConfig, SettingsError
from service.edge.held_records import Entry, HeldRecords
from service.edge.live_files import LiveRecording, create_held
from service.edge.mcap_fast import MessageAdder
from service.edge.mcap_files import find_unfinished, repair
from service.edge.private_files import create_private
from service.edge.recording_state import RecordingState, cause_of
from service.edge.thread_names import RECORDER, named
from service.edge.wire import schema

log = logging.getLogger("endo_ik.recorder")
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
TOPIC_SCHEMAS = {
    "request": "target_pose", "start": "record_start", "joints": "joint_command", "result": "ik_result",
    "rejected": "record_rejected", "dropped": "record_dropped",
}


def topic(instrument: str, kind: str) -> str:
    return f"/endo_ik/{instrument}/{kind}"


_MSGPACK, _JSON = "m", "j"
MIN_FREE_BYTES = 64 * 1024  # below this, a recovery is not tried (a file made now would fail at once)
SUMMARY_SECONDS = 30.0  # while recording fails, the log says so once, then this often
RETENTION_SECONDS = 60.0  # the age bound is applied this often (and the size bound after each rotation)
HANDOFF_SECONDS = 0.005  # the writer takes the records handed over this often (5 requests' at 1 kHz)
MAX_HANDED = 4096  # requests handed over and not yet written past which the one handing over writes them itself

# One record as written (held_records.Entry): (channel spec, data, log time ns, sequence). The spec is
# (_MSGPACK, instrument, kind, source, message encoding) or (_JSON, topic, schema name, schema body).
_Entry = Entry


@cache
def _msgpack_spec(instrument: str, kind: str, source: str, encoding: str) -> tuple[str, str, str, str, str]:
    """The one spec tuple of a msgpack channel, made once. The records of a request wait up to ``flush_seconds`` in
    the recorder (kept until their chunk is on disk): with a spec of their own each, 8 tuples per target stayed
    tracked by the garbage collector, and its collections in a 1 kHz stream (run on whichever thread allocates,
    the target worker's most often) walked thousands of them, 0.15-1.5 ms each. An entry whose parts are a shared
    spec, bytes and integers is untracked by the first collection that meets it
    (experiments/recorder_gc.py measures it)."""
    return (_MSGPACK, instrument, kind, source, encoding)


class Recorder:
    """Thread-safe MCAP writer with rotation, a background flush, retention, and a failure policy.

    A recording that cannot be written (disk full, folder or file removed, permission lost, an I/O error)
    is handled the same whatever the cause: :attr:`state` turns failing with its cause (the node reports
    it), the file is abandoned as it is on disk (complete up to its last flush; the next start repairs
    it), and the records that were not yet on disk, then every new one, are held in memory up to
    ``pending_bytes`` (:class:`~service.edge.held_records.HeldRecords`: past that the oldest requests' records are
    dropped, whole requests at a time, and counted). Every flush period a new file is tried; when one can be
    written it opens with an ``endo_ik.gap`` metadata record (since, until, cause, records lost, records written
    from memory, the file before) and the held records, and :attr:`state` is ok again. The folder is never
    recreated while serving (a missing folder may be an unmounted volume): recording resumes when it exists again.

    :param metadata: the ``endo_ik`` metadata record of every file (string values).
    """

    def __init__(self, config: RecorderConfig, metadata: dict[str, str]) -> None:
        self.config, self.metadata = config, metadata
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()  # set by a hand-over the writer has not seen yet (and to stop)
        self._closed = False
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._adder: MessageAdder | None = None
        self._channels: dict[tuple[str, ...], int] = {}
        self._channel_ids: dict[tuple, int] = {}  # a record's spec → its channel in the open file
        self._schemas: dict[str, int] = {}
        self._opened_at = 0.0
        self._count = 0
        self._file_messages = 0  # records in the open file (lost if the file is removed)
        self._unflushed: list[_Entry] = []  # added since the last fsync: held again if the file fails
        self._handed: deque[Sequence[_Entry]] = deque()  # requests' records handed over, not yet written (in order)
        self._held = HeldRecords(config.pending_bytes)  # while failing: for the next file
        self._failed_file: str | None = None  # the file abandoned at the failure
        self._lost_before = 0  # records lost before the current failure
        self._retention_due = True
        self._state = RecordingState()
        self._opener: Callable[[Path], BinaryIO] = create_private  # owner-only, no link; tests inject faults here
        self.path: Path | None = None
        self.files: list[Path] = []
        self.messages_written = 0
        config.folder.mkdir(parents=True, exist_ok=True, mode=0o700)  # a folder it makes is owner-only
        for unfinished in find_unfinished(config.folder):
            try:
                repair(unfinished)
            except LiveRecording:  # another service on this folder is writing it: it is not ours to touch
                log.info("%s is being written by another process: left to it", unfinished)
        self._flusher = threading.Thread(target=named(RECORDER, self._run), name="mcap-writer", daemon=True)

    @property
    def state(self) -> RecordingState:
        """The recording's health now (one snapshot; no lock: the recorder replaces it as a whole)."""
        return self._state

    def start(self) -> Recorder:
        """Apply retention, check the free space, open the first file and start the flusher.

        :raises SettingsError: with ``require_recording``, when less than one rotation is free.
        :raises OSError: when the first file cannot be made.
        """
        with self._lock:
            self._retain()
        self._check_free_space()
        with self._lock:
            self._open()
            assert self.path is not None
            self._state = RecordingState(file=self.path.name)
        self._flusher.start()
        return self

    def _check_free_space(self) -> None:
        free = shutil.disk_usage(self.config.folder).free
        if free >= self.config.max_bytes:
            return
        text = (f"recordings: {free / 2**20:.1f} MiB free in {self.config.folder}, less than one rotation "
                f"({self.config.max_bytes / 2**20:.0f} MiB)")
        if self.config.require_recording:
            raise SettingsError(f"{text}: not starting with --require-recording (free space, or lower --rotate-mb)")
        log.warning("%s: recording will fail when the disk fills; serving goes on (see --keep-mb)", text)

    # -- files ------------------------------------------------------------------------------------

    def _open(self, gap: dict[str, str] | None = None) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        while True:  # a name no file has (another recorder of this process may have taken this second's)
            self._count += 1
            path = self.config.folder / f"endo-ik_{stamp}_{os.getpid()}_{self._count:03d}.mcap"
            try:
                self._file = create_held(path, self._opener)  # locked while written: no other service repairs it
                break
            except FileExistsError:
                continue
        self.path = path
        writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=512 * 1024)
        self._writer, self._channels, self._schemas, self._channel_ids = writer, {}, {}, {}
        writer.start(profile="", library="endo-ik")
        self._adder = MessageAdder(writer)
        writer.add_metadata("endo_ik", self.metadata)
        if gap is not None:
            writer.add_metadata("endo_ik.gap", gap)
        self._opened_at = time.monotonic()
        self._file_messages = 0
        self._unflushed = []
        self.files.append(path)
        if self._state.ok:
            self._state = replace(self._state, file=path.name)
        if gap is None:
            log.info("recording to %s", path)  # a recovery says so itself, once it succeeded

    def _close(self) -> None:
        if self._writer is not None and self._file is not None:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._unflushed = []
        self._writer, self._file = None, None

    def _abandon(self) -> None:
        """Let go of the open file as it is (its last flush is on disk), whatever closing it says."""
        f, self._writer, self._file = self._file, None, None
        if f is not None:
            try:
                f.close()  # flushes what the buffer holds (it may fail again), then closes the descriptor
            except (OSError, ValueError):
                pass

    def _discard(self) -> None:
        """Remove a file a recovery made and could not write (it would hold nothing of use)."""
        path = self.path
        self._abandon()
        if path is not None:
            try:
                path.unlink()
            except OSError:
                pass
            if self.files and self.files[-1] == path:
                self.files.pop()
            self._count -= 1
        self.path = None

    def _check_file(self) -> None:
        """Raise ``FileNotFoundError`` when the open file is no longer at its path (removed, or its folder)."""
        assert self.path is not None and self._file is not None
        on_disk, ours = os.stat(self.path), os.fstat(self._file.fileno())
        if (on_disk.st_dev, on_disk.st_ino) != (ours.st_dev, ours.st_ino):
            raise FileNotFoundError(errno.ENOENT, "replaced by another file", str(self.path))

    # -- records ----------------------------------------------------------------------------------

    def _channel(self, spec: tuple) -> int:
        if spec[0] != _MSGPACK:  # a JSON spec holds its schema (a dict): keyed by its topic
            return self._register(spec)
        known = self._channel_ids.get(spec)  # the spec itself first: no topic string made per record
        if known is not None:
            return known
        self._channel_ids[spec] = channel = self._register(spec)
        return channel

    def _register(self, spec: tuple) -> int:
        key: tuple[str, ...]
        if spec[0] == _MSGPACK:
            _, instrument, kind, source, encoding = spec
            key = (topic(instrument, kind), source, encoding)
        else:
            key = (spec[1], "json")
        if key not in self._channels:
            assert self._writer is not None
            if spec[0] == _MSGPACK:
                name = TOPIC_SCHEMAS[kind]
                if name not in self._schemas:
                    self._schemas[name] = self._writer.register_schema(
                        name=name, encoding=SCHEMA_ENCODING, data=json.dumps(schema(name)).encode()
                    )
                meta = {"instrument": instrument}
                if source:
                    meta["source"] = source
                self._channels[key] = self._writer.register_channel(
                    topic=key[0], message_encoding=encoding, schema_id=self._schemas[name], metadata=meta
                )
            else:
                _, topic_name, schema_name, schema_body = spec
                if schema_name not in self._schemas:
                    self._schemas[schema_name] = self._writer.register_schema(
                        name=schema_name, encoding=SCHEMA_ENCODING, data=json.dumps(schema_body).encode())
                self._channels[key] = self._writer.register_channel(
                    topic=topic_name, message_encoding="json", schema_id=self._schemas[schema_name],
                    metadata={"units": "m (Foxglove)" if schema_name.startswith("foxglove.") else "mm, rad, deg"})
        return self._channels[key]

    def _add(self, entry: _Entry) -> None:
        assert self._adder is not None
        spec, data, log_time, sequence = entry
        self._adder.add(self._channel(spec), log_time, data, log_time, sequence & 0xFFFFFFFF)
        self._file_messages += 1
        self.messages_written += 1

    def write(self, instrument: str, kind: str, data: bytes, sequence: int, source: str | None = None,
              log_time_ns: int | None = None, message_encoding: str = MESSAGE_ENCODING) -> None:
        """Record ``data`` (msgpack bytes; a request's exact bytes may be ``json``, ``message_encoding`` says:
        a channel per encoding) on ``/endo_ik/<instrument>/<kind>``, linked by ``sequence``."""
        self.write_request(instrument, ((kind, data, sequence, source, log_time_ns, message_encoding),))

    def write_json(self, topic_name: str, schema_name: str, schema_body: dict, data: bytes, sequence: int,
                   log_time_ns: int) -> None:
        """Record a JSON message (a derived, human-facing channel) with its JSON Schema."""
        self._put(((_JSON, topic_name, schema_name, schema_body), data, log_time_ns, sequence))

    def write_request(self, instrument: str, records: Sequence[tuple[str, bytes, int, str | None, int | None, str]]
                      ) -> None:
        """Record one request's records at once, in order: each ``(kind, data, sequence, source, log_time_ns,
        message_encoding)`` as :meth:`write` takes them. Handed over to the writer (:meth:`_hand_over`); the log
        time of a record without one is now."""
        now = time.time_ns()
        self._hand_over([(_msgpack_spec(instrument, kind, source or "", encoding), data,
                          now if log_time is None else log_time, sequence)
                         for kind, data, sequence, source, log_time, encoding in records])

    def _put(self, entry: _Entry) -> None:
        self._hand_over((entry,))

    def _hand_over(self, entries: Sequence[_Entry]) -> None:
        """Queue one request's records for the writer (a deque's append: no lock, no I/O, in the order handed
        over); past :data:`MAX_HANDED` requests waiting (the writer is behind) the caller writes them itself."""
        if self._closed:
            return  # the service is stopping
        self._handed.append(entries)
        if not self._wake.is_set():
            self._wake.set()
        if len(self._handed) > MAX_HANDED:
            self.drain()

    def drain(self) -> None:
        """Write every record handed over so far (the writer does every :data:`HANDOFF_SECONDS`; :meth:`flush`
        and :meth:`close` do first). Its effect on :attr:`state` is seen when this returns."""
        with self._lock:
            self._drain()

    def _drain(self) -> None:
        """:meth:`drain` with the lock held."""
        handed = self._handed
        while handed:
            self._put_many(handed.popleft())

    def _put_many(self, entries: Sequence[_Entry]) -> None:
        """Write one request's records (the lock held): into the open file, or held while the recording fails."""
        if self._closed:
            return  # the service is stopping
        if not self._state.ok:
            for entry in entries:
                self._hold(entry)
            return
        assert self._file is not None
        added = 0
        try:
            for entry in entries:
                self._add(entry)
                self._unflushed.append(entry)
                added += 1
            too_big = self._file.tell() > self.config.max_bytes
            too_old = time.monotonic() - self._opened_at > self.config.max_seconds
            if too_big or too_old:
                self._close()
                self._retention_due = True
                self._open()
        except OSError as err:
            self._fail(err)
            for entry in entries[added:]:
                self._hold(entry)

    def _hold(self, entry: _Entry) -> None:
        """Keep a record for the next file, within the bound (the oldest requests' records go first)."""
        lost = self._held.add(entry)
        self._state = replace(self._state, records_pending=self._held.records, bytes_pending=self._held.bytes,
                              records_lost=self._state.records_lost + lost)

    def _lost(self, n: int) -> None:
        self._state = replace(self._state, records_lost=self._state.records_lost + n)

    def _fail(self, err: BaseException, vanished: bool = False) -> None:
        """The open file failed: abandon it, hold what was not on disk, report (once) and retry later."""
        first = self._state.ok
        where = self.path if self.path is not None else self.config.folder
        if first:
            self._failed_file = self.path.name if self.path is not None else None
            self._lost_before = self._state.records_lost
            self._held.new_failure()
        unflushed, self._unflushed = self._unflushed, []
        self._abandon()
        self.path = None
        self._state = self._state.failing(cause_of(err, where), time.time_ns())
        if vanished:  # what was flushed went with the file
            self._lost(self._file_messages - len(unflushed))
        for entry in unflushed:
            self._hold(entry)
        if first:
            then = ("targets and solves are rejected until it recovers (--require-recording)"
                    if self.config.require_recording else "serving goes on")
            log.error("recording fails: %s; %s; records are held in memory up to %.0f MiB for the next file, "
                      "then dropped (counted); a new file is tried every %g s",
                      self._state.cause, then, self.config.pending_bytes / 2**20, self.config.flush_seconds)

    def _recover(self) -> None:
        """While failing: try a new file with the gap's metadata and the held records."""
        with self._lock:
            if self._closed or self._state.ok:
                return
            folder = self.config.folder
            if not folder.is_dir():
                self._state = self._state.failing(
                    f"recordings folder missing: {folder} (not recreated while serving: it may be an unmounted "
                    "volume; recording resumes when it exists)", time.time_ns())
                return
            try:
                if shutil.disk_usage(folder).free < MIN_FREE_BYTES:
                    return  # still full: the cause stands
            except OSError:
                pass
            state = self._state
            held = self._held.entries()
            now, written_before = time.time_ns(), self.messages_written
            gap = {"since_ns": str(state.since_ns), "until_ns": str(now), "cause": state.cause or "",
                   "records_lost": str(state.records_lost - self._lost_before), "records_from_memory": str(len(held)),
                   "previous_file": self._failed_file or ""}
            try:
                self._open(gap)
                for entry in held:
                    self._add(entry)
                    self._unflushed.append(entry)
                assert self._writer is not None and self._file is not None
                self._writer.flush()
                os.fsync(self._file.fileno())
                self._unflushed = []
            except OSError as err:
                where = self.path or folder
                self._discard()
                self.messages_written = written_before  # counted by _add, not kept
                self._state = self._state.failing(cause_of(err, where), time.time_ns())
                return
            self._held.clear()
            assert self.path is not None
            self._state = state.recovered(self.path.name)
            self._retention_due = True
            log.warning("recording recovered after %.1f s (%s): %s records lost, %d written from memory; "
                        "now %s (its endo_ik.gap metadata states the gap)", (now - (state.since_ns or now)) / 1e9,
                        state.cause, gap["records_lost"], len(held), self.path)

    def flush(self) -> None:
        """Write what was handed over, close the open chunk and write it to disk now (fsync); a failure turns
        :attr:`state` failing."""
        with self._lock:
            self._drain()
            if self._closed or self._writer is None or self._file is None:
                return
            try:
                self._check_file()
            except FileNotFoundError as err:
                self._fail(err, vanished=True)
                return
            except OSError as err:
                self._fail(err)
                return
            try:
                self._writer.flush()
                os.fsync(self._file.fileno())
                self._unflushed = []
            except OSError as err:
                self._fail(err)

    def _retain(self) -> None:
        """The folder's bound (size, age); never the open file. Called with the lock held."""
        self._retention_due = False
        retention.apply(self.config.folder, self.config.keep_bytes, self.config.keep_seconds, self.path)

    def _run(self) -> None:
        """The writer: what was handed over, at most every :data:`HANDOFF_SECONDS` (woken by a hand-over: idle, it
        sleeps); every ``flush_seconds`` the flush (or, while failing, a recovery) and the folder's bounds."""
        last_flush = last_summary = last_retention = time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(max(last_flush + self.config.flush_seconds - time.monotonic(), 0.0))
            self._wake.clear()
            try:
                if self._handed:
                    self.drain()
                if time.monotonic() - last_flush < self.config.flush_seconds:
                    self._stop.wait(HANDOFF_SECONDS)  # the next records gather meanwhile: a few requests a pass
                    continue
                last_flush = time.monotonic()
                if self._state.ok:
                    self.flush()
                    last_summary = time.monotonic()
                else:
                    self._recover()
                    if not self._state.ok and time.monotonic() - last_summary >= SUMMARY_SECONDS:
                        last_summary = time.monotonic()
                        log.warning("%s", self._state.describe(time.time_ns()))
                if self._retention_due or time.monotonic() - last_retention >= RETENTION_SECONDS:
                    last_retention = time.monotonic()
                    with self._lock:
                        if not self._closed:
                            self._retain()
            except Exception:  # unforeseen: the loop must go on (the next period retries)
                log.exception("recording flush failed")

    def close(self) -> None:
        """Finish the current file (summary, footer); idempotent. Never raises for a failing recording."""
        self._stop.set()
        self._wake.set()
        with self._lock:
            if self._closed:
                return
            self._drain()  # what was handed over: into the file, or held (and then lost, below)
            self._closed = True
            if self._state.ok:
                try:
                    self._close()
                    self._retain()  # the rotations since the flusher's last pass, and the footer's growth
                except OSError as err:
                    self._abandon()
                    log.error("recording could not be finished: %s; the next start repairs %s",
                              cause_of(err, self.path), self.path)
            else:
                log.error("stopping while %s: the records held in memory are lost",
                          self._state.describe(time.time_ns()))
                self._abandon()
