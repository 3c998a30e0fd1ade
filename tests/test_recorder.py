"""The MCAP recorder on its own: rotation by size and by age, flush, repair of a cut file."""

from __future__ import annotations

import time
from collections.abc import Callable

from mcap.reader import make_reader

from service.edge.mcap_files import copy_records, find_unfinished, is_finished, read_complete_records, repair
from service.edge.recorder import Recorder, RecorderConfig


def _count(paths) -> int:
    total = 0
    for p in paths:
        with p.open("rb") as f:
            total += sum(1 for _ in make_reader(f).iter_messages())
    return total


def test_files_rotate_by_size_and_every_file_is_complete_with_its_metadata(tmp_path):
    rec = Recorder(RecorderConfig(tmp_path, max_bytes=4000, flush_seconds=0.05), {"who": "test"}).start()
    for i in range(400):
        rec.write("left", "request", bytes(50), i)
        if i % 40 == 0:
            time.sleep(0.06)  # let the flusher write chunks, so that the size grows
    rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) > 2 and all(is_finished(p) for p in files)
    assert _count(files) == 400
    for p in files:
        with p.open("rb") as f:
            assert {m.name: m.metadata for m in make_reader(f).iter_metadata()}["endo_ik"] == {"who": "test"}


def test_files_rotate_by_age(tmp_path):
    rec = Recorder(RecorderConfig(tmp_path, max_seconds=0.2, flush_seconds=0.05), {}).start()
    for i in range(5):
        rec.write("left", "request", b"x", i)
        time.sleep(0.25)
    rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 4 and _count(files) == 5


def test_a_file_cut_after_a_flush_is_repaired_with_everything_flushed(tmp_path):
    rec = Recorder(RecorderConfig(tmp_path, flush_seconds=10.0), {}).start()
    for i in range(10):
        rec.write("left", "request", bytes([i]), i)
    rec.flush()
    size = rec.path.stat().st_size
    for i in range(10, 20):
        rec.write("left", "request", bytes([i]), i)
    path = rec.path
    # a crash: the writer never finishes; what is on disk is what the last flush wrote
    data = path.read_bytes()[:size]
    rec.close()
    path.write_bytes(data)
    assert find_unfinished(tmp_path) == [path]
    repair(path)
    assert is_finished(path)
    _, _, messages, _, truncated = read_complete_records(path)
    assert [m.data for m in messages] == [bytes([i]) for i in range(10)] and not truncated


def test_a_file_another_recorder_is_writing_is_neither_repaired_nor_removed(tmp_path):
    import pytest

    from service.edge import retention
    from service.edge.live_files import LiveRecording, is_live

    writing = Recorder(RecorderConfig(tmp_path, flush_seconds=0.05), {"who": "first"}).start()
    try:
        writing.write("left", "request", b"live", 0)
        writing.flush()
        live = writing.path
        assert is_live(live) and not is_finished(live)
        with pytest.raises(LiveRecording):
            repair(live)
        second = Recorder(RecorderConfig(tmp_path, flush_seconds=0.05), {"who": "second"}).start()  # repairs no file
        second.close()
        assert live.exists() and not is_finished(live)
        assert retention.apply(tmp_path, keep_bytes=1, keep_seconds=None, open_path=None) == [second.path]
        assert live.exists()
    finally:
        writing.close()
    assert not is_live(live) and is_finished(live)
    assert [m.data for m in read_complete_records(live)[2]] == [b"live"]


def test_copy_records_keeps_what_it_is_told_with_its_schemas_times_and_sequences(tmp_path):
    from mcap.writer import Writer

    from service.edge import config, recorder

    assert recorder.RecorderConfig is config.RecorderConfig  # one definition, the service configuration's
    src = tmp_path / "src"
    rec = Recorder(RecorderConfig(src), {"who": "test"}).start()
    for i in range(6):
        rec.write("left", "request", bytes([i]), i, log_time_ns=1000 + i)
        rec.write("left", "result", bytes([10 + i]), i, log_time_ns=2000 + i)
        rec.write_json("/endo_ik/left/viz/plot", "endo_ik.plot", {"type": "object"}, b"{}", i, 3000 + i)
    rec.close()
    schemas, channels, messages, metas, _ = read_complete_records(rec.files[0])
    out = tmp_path / "copy.mcap"
    with out.open("wb") as f:
        writer = Writer(f)
        writer.start()
        copied = copy_records(writer, schemas, channels, messages, metas, keep=lambda c: "/viz/" not in c.topic)
        writer.finish()
    assert copied == 12
    with out.open("rb") as f:
        reader = make_reader(f)
        got = [(c.topic, s.name, m.data, m.log_time, m.publish_time, m.sequence)
               for s, c, m in reader.iter_messages(log_time_order=False)]
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        assert sorted(s.name for s in summary.schemas.values()) == ["ik_result", "target_pose"]  # not the viz one
    with out.open("rb") as f:
        assert {m.name: m.metadata for m in make_reader(f).iter_metadata()}["endo_ik"] == {"who": "test"}
    topic = {c.id: (c.topic, {s.id: s.name for s in schemas}[c.schema_id]) for c in channels}
    expected = [(*topic[m.channel_id], m.data, m.log_time, m.publish_time, m.sequence) for m in messages
                if "/viz/" not in topic[m.channel_id][0]]
    assert got == expected and len(got) == 12
    # each channel once, though the source's summary repeats them
    assert sorted(c.topic for c in summary.channels.values()) == ["/endo_ik/left/request", "/endo_ik/left/result"]


def test_the_state_names_the_open_file_through_rotations_and_a_normal_run_loses_nothing(tmp_path):
    rec = Recorder(RecorderConfig(tmp_path, max_bytes=4000, flush_seconds=0.05), {}).start()
    assert rec.state.ok and rec.state.file == rec.path.name and rec.state.failures == 0
    for i in range(300):
        rec.write("left", "request", bytes(50), i)
        if i % 30 == 0:
            time.sleep(0.06)
    assert len(rec.files) > 1 and rec.state.file == rec.path.name == rec.files[-1].name
    rec.close()
    assert rec.state.ok and rec.state.records_lost == 0 and _count(rec.files) == 300


def _mcap_bytes(messages: list[tuple[int, int, bytes, int]], n_channels: int, chunk_size: int,
                fast: Callable[[int], bool]) -> bytes:
    """A recording of ``messages`` ``(channel, log time, data, sequence)`` on ``n_channels`` channels: message ``k``
    through service/edge/mcap_fast.py where ``fast(k)``, else through mcap's own ``Writer.add_message``."""
    import io

    from mcap.writer import CompressionType, Writer

    from service.edge.mcap_fast import MessageAdder

    buffer = io.BytesIO()
    writer = Writer(buffer, compression=CompressionType.ZSTD, chunk_size=chunk_size)
    writer.start(profile="", library="endo-ik")
    schema = writer.register_schema(name="s", encoding="jsonschema", data=b"{}")
    channels = [writer.register_channel(topic=f"/t{k}", message_encoding="msgpack", schema_id=schema)
                for k in range(n_channels)]
    adder = MessageAdder(writer)
    assert adder.fast
    for k, (channel, log_time, data, sequence) in enumerate(messages):
        if fast(k):
            adder.add(channels[channel], log_time, data, log_time, sequence)
        else:
            writer.add_message(channels[channel], log_time=log_time, data=data, publish_time=log_time,
                               sequence=sequence)
    writer.finish()
    return buffer.getvalue()


def test_the_fast_message_path_writes_the_files_mcaps_writer_writes_byte_for_byte(tmp_path):
    """service/edge/mcap_fast.py against mcap's own Writer.add_message: the same records, chunks, indexes and
    summary, on several channels, across chunk boundaries, with times out of order."""
    import io
    import random

    rng = random.Random(5)
    messages = [(rng.randrange(3), 1_797_000_000_000_000_000 + rng.randrange(10**9), rng.randbytes(rng.randrange(400)),
                 rng.randrange(2**32)) for _ in range(3000)]
    mcaps = _mcap_bytes(messages, 3, 64 * 1024, lambda k: False)
    fast = _mcap_bytes(messages, 3, 64 * 1024, lambda k: True)
    assert mcaps == fast
    read = list(make_reader(io.BytesIO(fast)).iter_messages(log_time_order=False))
    assert [(m.log_time, m.data, m.sequence) for _, _, m in read] == [(t, d, s) for _, t, d, s in messages]


def test_the_fast_path_and_mcaps_own_add_message_mixed_on_one_writer_write_mcaps_bytes():
    """A chunk indexed by both (mcap's add_message called on a writer the fast path also adds to): the packed index
    holds both, in the chunk's order, as mcap's writer alone would have written it."""
    import random

    rng = random.Random(6)
    messages = [(rng.randrange(2), 1_797_000_000_000_000_000 + k, rng.randbytes(rng.randrange(200)), k)
                for k in range(2000)]
    mcaps = _mcap_bytes(messages, 2, 32 * 1024, lambda k: False)
    assert _mcap_bytes(messages, 2, 32 * 1024, lambda k: k % 3 != 0) == mcaps
