"""MCAP recording of everything the service receives and sends; rotation, periodic flush, crash repair.

Layout (also in the README). One file holds every instrument of a service process; each record's
MCAP ``sequence`` is the service-wide request number that links a request to its start state,
commands and result. Topics, all ``message_encoding = msgpack``, schemas in ``schemas/``:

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

Files are ``endo-ik_<UTC start>_<n>.mcap`` and rotate past ``max_bytes`` or ``max_seconds``. Every
``flush_seconds`` the open chunk is closed and written, so a crash loses at most about that much;
:func:`repair` rewrites such an unfinished file as a complete one on the next start.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from service.edge.config import RecorderConfig
from service.edge.wire import schema

log = logging.getLogger("endo_ik.recorder")
MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
TOPIC_SCHEMAS = {
    "request": "target_pose", "start": "record_start", "joints": "joint_command", "result": "ik_result",
    "rejected": "record_rejected", "dropped": "record_dropped",
}


def topic(instrument: str, kind: str) -> str:
    return f"/endo_ik/{instrument}/{kind}"


class Recorder:
    """Thread-safe MCAP writer with rotation and a background flush.

    :param metadata: the ``endo_ik`` metadata record of every file (string values).
    """

    def __init__(self, config: RecorderConfig, metadata: dict[str, str]) -> None:
        self.config, self.metadata = config, metadata
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._opened_at = 0.0
        self._count = 0
        self.path: Path | None = None
        self.files: list[Path] = []
        self.messages_written = 0
        config.folder.mkdir(parents=True, exist_ok=True)
        for unfinished in find_unfinished(config.folder):
            repair(unfinished)
        self._flusher = threading.Thread(target=self._flush_loop, name="mcap-flush", daemon=True)

    def start(self) -> Recorder:
        with self._lock:
            self._open()
        self._flusher.start()
        return self

    def _open(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        self._count += 1
        path = self.config.folder / f"endo-ik_{stamp}_{os.getpid()}_{self._count:03d}.mcap"
        self._file = path.open("wb")
        writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=512 * 1024)
        writer.start(profile="", library="endo-ik")
        writer.add_metadata("endo_ik", self.metadata)
        self._writer, self._channels, self._schemas = writer, {}, {}
        self._opened_at = time.monotonic()
        self.path = path
        self.files.append(path)
        log.info("recording to %s", path)

    def _close(self) -> None:
        if self._writer is not None and self._file is not None:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        self._writer, self._file = None, None

    def _channel(self, instrument: str, kind: str, source: str | None) -> int:
        key = (topic(instrument, kind), source or "")
        if key not in self._channels:
            assert self._writer is not None
            name = TOPIC_SCHEMAS[kind]
            if name not in self._schemas:
                self._schemas[name] = self._writer.register_schema(
                    name=name, encoding=SCHEMA_ENCODING, data=json.dumps(schema(name)).encode()
                )
            meta = {"instrument": instrument}
            if source:
                meta["source"] = source
            self._channels[key] = self._writer.register_channel(
                topic=key[0], message_encoding=MESSAGE_ENCODING, schema_id=self._schemas[name], metadata=meta
            )
        return self._channels[key]

    def write(self, instrument: str, kind: str, data: bytes, sequence: int, source: str | None = None,
              log_time_ns: int | None = None) -> None:
        """Record ``data`` (msgpack bytes) on ``/endo_ik/<instrument>/<kind>``, linked by ``sequence``."""
        now = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self._writer is None:
                return  # closed: the service is stopping
            self._writer.add_message(self._channel(instrument, kind, source), log_time=now, data=data,
                                     publish_time=now, sequence=sequence & 0xFFFFFFFF)
            self.messages_written += 1
            assert self._file is not None
            too_big = self._file.tell() > self.config.max_bytes
            too_old = time.monotonic() - self._opened_at > self.config.max_seconds
            if too_big or too_old:
                self._close()
                self._open()

    def write_json(self, topic_name: str, schema_name: str, schema_body: dict, data: bytes, sequence: int,
                   log_time_ns: int) -> None:
        """Record a JSON message (a derived, human-facing channel) with its JSON Schema."""
        with self._lock:
            if self._writer is None:
                return
            key = (topic_name, "json")
            if key not in self._channels:
                if schema_name not in self._schemas:
                    self._schemas[schema_name] = self._writer.register_schema(
                        name=schema_name, encoding=SCHEMA_ENCODING, data=json.dumps(schema_body).encode())
                self._channels[key] = self._writer.register_channel(
                    topic=topic_name, message_encoding="json", schema_id=self._schemas[schema_name],
                    metadata={"units": "m (Foxglove)" if schema_name.startswith("foxglove.") else "mm, rad, deg"})
            self._writer.add_message(self._channels[key], log_time=log_time_ns, data=data, publish_time=log_time_ns,
                                     sequence=sequence & 0xFFFFFFFF)
            self.messages_written += 1

    def flush(self) -> None:
        """Close the open chunk and write it to disk now."""
        with self._lock:
            if self._writer is not None and self._file is not None:
                self._writer.flush()
                os.fsync(self._file.fileno())

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.config.flush_seconds):
            try:
                self.flush()
            except Exception:  # a failed flush must not end recording; the next one retries
                log.exception("recording flush failed")

    def close(self) -> None:
        """Finish the current file (summary, footer); idempotent."""
        self._stop.set()
        with self._lock:
            self._close()


def is_finished(path: Path) -> bool:
    """Whether ``path`` ends with the MCAP footer magic (a file its writer finished)."""
    with path.open("rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), os.SEEK_END)
        return f.read() == MAGIC


def find_unfinished(folder: Path) -> list[Path]:
    return [p for p in sorted(folder.glob("*.mcap")) if not is_finished(p)]


_READ_ERRORS = (McapError, EOFError, ValueError, OSError, KeyError, AssertionError, struct.error, zstandard.ZstdError)


def read_complete_records(path: Path) -> tuple[list[Schema], list[Channel], list[Message], list[Metadata], bool]:
    """Every complete record of a possibly truncated file, in order; the flag says whether it was cut short."""
    schemas, channels, messages, metas = [], [], [], []
    truncated = False
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas.append(record)
                elif isinstance(record, Channel):
                    channels.append(record)
                elif isinstance(record, Message):
                    messages.append(record)
                elif isinstance(record, Metadata):
                    metas.append(record)
        except _READ_ERRORS as exc:
            # Whatever the cut broke (a length, a chunk, its compression), nothing after it is trustworthy.
            truncated = True
            log.debug("%s: stopped reading at %s", path, exc)
    return schemas, channels, messages, metas, truncated


def copy_records(writer: Writer, schemas: Iterable[Schema], channels: Iterable[Channel], messages: Iterable[Message],
                 metas: Iterable[Metadata], keep: Callable[[Channel], bool] | None = None) -> int:
    """Copy records (as :func:`read_complete_records` returns them) into a started ``writer``: the metadata,
    then the channels that ``keep`` accepts (all by default) with their schemas, then those channels'
    messages in order, each with its log and publish times and sequence. Returns the messages copied.

    Ids are the writer's own; each schema and channel is written once, and a schema no kept channel
    uses is left out.
    """
    for meta in metas:
        writer.add_metadata(meta.name, meta.metadata)
    by_id = {s.id: s for s in schemas}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    for c in channels:
        if c.id in channel_ids or (keep is not None and not keep(c)):
            continue  # a finished file repeats its channels (and schemas) in its summary: each once
        s = by_id.get(c.schema_id)  # None: schema id 0 (none), or one the cut lost
        if s is not None and s.id not in schema_ids:
            schema_ids[s.id] = writer.register_schema(s.name, s.encoding, s.data)
        channel_ids[c.id] = writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                    c.metadata)
    copied = 0
    for m in messages:
        if m.channel_id in channel_ids:
            writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            copied += 1
    return copied


def repair(path: Path) -> Path:
    """Rewrite an unfinished recording as a complete MCAP file with every record it holds.

    The original bytes are kept beside it as ``<name>.unfinished`` until the rewrite is on disk.
    """
    schemas, channels, messages, metas, _ = read_complete_records(path)
    backup = path.with_name(path.name + ".unfinished")
    os.replace(path, backup)
    tmp = path.with_name(path.name + ".repairing")
    with tmp.open("wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="", library="endo-ik (repaired)")
        kept = copy_records(writer, schemas, channels, messages, metas)
        writer.add_metadata("endo_ik.repair", {"from": backup.name, "messages": str(kept)})
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    backup.unlink()
    log.warning("repaired unfinished recording %s: %d messages kept", path, kept)
    return path
