"""The MCAP recorder on its own: rotation by size and by age, flush, repair of a cut file."""

from __future__ import annotations

import time

from mcap.reader import make_reader

from service.edge.recorder import Recorder, RecorderConfig, find_unfinished, is_finished, read_complete_records, repair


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
