"""The recording-fault policy's memory bound alone: whole requests, oldest first, and a dropped request's later
records dropped with it (tests/test_recording_faults.py runs it inside the recorder, against real faults)."""

from __future__ import annotations

from service.edge.held_records import RECORD_OVERHEAD, HeldRecords


def _entry(sequence: int, size: int = 40) -> tuple:
    return (("m", "left", "result", "", "msgpack"), b"x" * size, sequence, sequence)


def test_the_oldest_requests_go_whole_past_the_bound_and_their_later_records_with_them():
    one = 40 + RECORD_OVERHEAD
    held = HeldRecords(limit=5 * one)
    assert [held.add(_entry(s)) for s in (1, 1, 2, 2, 3)] == [0, 0, 0, 0, 0]
    assert (held.records, held.bytes) == (5, 5 * one)
    assert held.add(_entry(4)) == 2  # request 1, both its records, makes room
    assert [e[3] for e in held.entries()] == [2, 2, 3, 4]
    assert held.add(_entry(1)) == 1  # a late record of request 1: lost with the rest of it, not half-held
    assert (held.records, held.bytes) == (4, 4 * one)
    held.add(_entry(3))  # a request's records stay together, in order, whatever came between
    assert [e[3] for e in held.entries()] == [2, 2, 3, 3, 4]
    held.clear()
    assert (held.records, held.bytes, held.entries()) == (0, 0, [])
    assert held.add(_entry(1)) == 1  # still this failure: request 1 stays dropped
    held.new_failure()
    assert held.add(_entry(1)) == 0 and held.records == 1
