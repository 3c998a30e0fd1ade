"""MCAP files as the service leaves them: whether a file is finished, every complete record of one a crash cut
short, copying records into another file, and repair (an unfinished file rewritten whole).

The reading side of the recordings: replay (:mod:`service.tools.replay`), the Foxglove export and the tests read
through this module, and the writer (:mod:`service.edge.recorder`) uses it only to repair at start. The layout of
a recording (its topics, schemas and metadata) is the writer's docstring.
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Callable, Iterable
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from service.edge.live_files import LiveRecording, hold
from service.edge.private_files import create_private

log = logging.getLogger("endo_ik.recorder")
MAGIC = b"\x89MCAP0\r\n"  # an MCAP file's first and last 8 bytes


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

    The original bytes are kept beside it as ``<name>.unfinished`` until the rewrite is on disk. The file's writer
    lock (:mod:`service.edge.live_files`) is held throughout.

    :raises LiveRecording: when another process is writing it (it holds the lock): it is left as it is.
    """
    with path.open("rb") as held:
        try:  # the writer's lock, held until the rewrite is in place: a second repairer skips it too
            hold(held)
        except BlockingIOError:
            raise LiveRecording(path) from None
        if is_finished(path):  # finished by its writer, or repaired by another process, since it was listed
            return path
        schemas, channels, messages, metas, _ = read_complete_records(path)
        backup = path.with_name(path.name + ".unfinished")
        os.replace(path, backup)
        tmp = path.with_name(path.name + ".repairing")
        tmp.unlink(missing_ok=True)  # a rewrite a crash cut short (or anything planted there) goes first
        with create_private(tmp) as f:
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
