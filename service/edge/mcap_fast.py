"""mcap's ``Writer.add_message`` and its chunks' message indexes, the same bytes in a tenth of the time.

The mcap package's writer is plain Python: ``add_message`` builds a ``Message`` and writes it field by field,
through a method call and a ``struct.pack`` per field, about 12 µs a message here, and the service records four
messages per request (its request, start, command and result): at a haptic master's 1 kHz that alone was a
third of the service's own time per target. :class:`MessageAdder` does what ``add_message`` does to the
writer's state (the statistics, the open chunk's message index, times and count, then the chunk's size check)
with one ``struct.pack`` per message, so the file is the same byte for byte (``tests/test_recorder.py`` writes a
recording both ways and compares the files).

A chunk's message indexes (a timestamp and an offset per message) are kept by mcap as a ``(time, offset)`` tuple
per message, which the garbage collector walks until the chunk is written, and written by ``MessageIndex.write``
with two ``struct.pack`` calls per message, holding the GIL: a 512-KiB chunk of the service's records finalized in
2.7 ms alone. :class:`PackedIndex` keeps them packed as they come and writes them at once, the same bytes: 0.6 ms
(experiments/recorder_gc.py).

It reaches into the writer's private state, so it is used only with the mcap release it was written against
(:data:`WRITTEN_FOR`, the one ``requirements/service.txt`` pins) and a chunked writer; with any other it calls
``Writer.add_message`` itself.
"""

from __future__ import annotations

import struct
from importlib.metadata import version
from typing import Any

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

WRITTEN_FOR = "1.6.0"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_FIELDS = 2 + 4 + 8 + 8  # a Message record's bytes before its data
_PAIR = struct.Struct("<QQ")  # a MessageIndex entry: log time, offset in the chunk
_INDEX_HEAD = struct.Struct("<HI")  # a MessageIndex record's channel id and its entries' length in bytes


class PackedIndex(MessageIndex):
    """A chunk's message index for one channel, kept packed: each message's timestamp and offset appended as the
    16 bytes the index record holds (:meth:`add`), written at once (:meth:`write`, mcap's bytes). ``records`` stays
    empty: a tuple per message would stay tracked by the garbage collector until the chunk is written."""

    def __init__(self, channel_id: int) -> None:
        super().__init__(channel_id=channel_id, records=[])
        self.packed = bytearray()

    def add(self, log_time: int, offset: int) -> None:
        self.packed += _PAIR.pack(log_time, offset)

    def write(self, stream: Any) -> None:
        packed = self.packed
        if self.records:  # mcap's own add_message indexed into this chunk too: both, in the chunk's order
            pairs = sorted([*_PAIR.iter_unpack(packed), *self.records], key=lambda pair: pair[1])
            packed = bytearray(b"".join(_PAIR.pack(*pair) for pair in pairs))
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(_INDEX_HEAD.pack(self.channel_id, len(packed)))
        stream.write(packed)
        stream.finish_record()


class MessageAdder:
    """``add(channel_id, log_time, data, publish_time, sequence)``: ``writer.add_message``'s effect, faster.

    :param writer: a started :class:`mcap.writer.Writer`; :attr:`fast` says whether the short path is taken."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        chunk = getattr(writer, "_Writer__chunk_builder", None)
        self.fast = version("mcap") == WRITTEN_FOR and chunk is not None
        if self.fast:
            self._statistics: Any = writer._Writer__statistics  # type: ignore[attr-defined]
            self._chunk: Any = chunk
            self._maybe_finalize = writer._Writer__maybe_finalize_chunk  # type: ignore[attr-defined]

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        if not self.fast:
            self.writer.add_message(channel_id, log_time=log_time, data=data, publish_time=publish_time,
                                    sequence=sequence)
            return
        stats, chunk = self._statistics, self._chunk
        if stats.message_count == 0:  # the writer's statistics, as add_message keeps them
            stats.message_start_time = log_time
        elif log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0:  # the open chunk's, as ChunkBuilder.add_message keeps them
            chunk.message_start_time = log_time
        elif log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = PackedIndex(channel_id)
        buffer = chunk.record_writer._buffer  # replaced whenever a chunk is finished: read each time
        if type(index) is PackedIndex:
            index.add(log_time, buffer.tell())
        else:  # made by mcap's own add_message in this chunk: its kind of entry
            index.records.append((log_time, buffer.tell()))
        chunk.num_messages += 1
        buffer.write(_MESSAGE.pack(Opcode.MESSAGE, _FIELDS + len(data), channel_id, sequence, log_time, publish_time))
        buffer.write(data)
        self._maybe_finalize()
