"""The records a failing recording keeps for its next file: the memory bound of the recording-fault policy.

While recording fails (docs/recordings.md), every record that has not reached a file is held here, by request
(its MCAP sequence), oldest request first, within a bound on their bytes (each record's data plus
:data:`RECORD_OVERHEAD`). Past the bound the oldest requests go, whole: a request is recorded with all its records
or none, so a request whose first records went loses the later ones too. The writer (:mod:`service.edge.recorder`)
decides when records are held and writes them, in order, to the file that ends the gap.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

RECORD_OVERHEAD = 160  # bytes a held record costs beyond its data (its tuple, its bytes object): the bound counts both

# One record as the writer holds it: (channel spec, data, log time ns, sequence).
Entry = tuple[tuple[Any, ...], bytes, int, int]


def _size(entry: Entry) -> int:
    return len(entry[1]) + RECORD_OVERHEAD


class HeldRecords:
    """Records by request, oldest first, within ``limit`` bytes.

    :ivar records: records held now. :ivar bytes: their size, overhead included.
    """

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.records = 0
        self.bytes = 0
        self._groups: OrderedDict[int, list[Entry]] = OrderedDict()
        self._evicted_upto = -1  # the newest request dropped past the bound in this failure: its later records go

    def new_failure(self) -> None:
        """A failure begins: the requests dropped in an earlier one no longer bar their sequence numbers."""
        self._evicted_upto = -1

    def add(self, entry: Entry) -> int:
        """Hold ``entry``; returns how many records were lost by it (its own, or the oldest requests' past the
        bound)."""
        sequence = entry[3]
        group = self._groups.get(sequence)
        if group is None:
            if sequence <= self._evicted_upto:
                return 1  # its request's first records were dropped: the rest goes with them
            group = self._groups[sequence] = []
        group.append(entry)
        self.records += 1
        self.bytes += _size(entry)
        lost = 0
        while self.bytes > self.limit and self._groups:
            old_sequence, old = self._groups.popitem(last=False)
            self._evicted_upto = max(self._evicted_upto, old_sequence)
            self.bytes -= sum(_size(e) for e in old)
            self.records -= len(old)
            lost += len(old)
        return lost

    def entries(self) -> list[Entry]:
        """Every held record, request by request, each request's in the order they came."""
        return [e for group in self._groups.values() for e in group]

    def clear(self) -> None:
        """They are on disk now (the gap's file)."""
        self._groups.clear()
        self.records = self.bytes = 0
