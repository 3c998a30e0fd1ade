"""The node's counters: what each event adds (:class:`Count`), a span's sums (:class:`Counters`), and the
totals and summary window that one call updates together (:class:`Tally`)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

KEEP_SOLVE_TIMES = 10_000  # the totals keep about this many solve times (for p50/p99), the newest


@dataclass(frozen=True, slots=True)
class Count:
    """What one event adds to the counters: requests served, a verdict (``reached``, ``unreachable``,
    ``timed_out``, ``failed``), inputs rejected, targets dropped, joint commands sent, and a solve time (µs)."""

    requests: int = 0
    verdict: str | None = None
    rejected: int = 0
    dropped: int = 0
    commands: int = 0
    solve_us: float | None = None


def keep_newest(values: list[float], value: float, keep: int | None) -> None:
    """Append ``value``; with ``keep``, the oldest half goes once there are more than ``keep``."""
    values.append(value)
    if keep is not None and len(values) > keep:
        del values[: keep // 2]


@dataclass
class Counters:
    """Counts over a span (the totals since start, or a summary window); :meth:`as_dict` is the status payload."""

    requests: int = 0
    reached: int = 0
    unreachable: int = 0
    timed_out: int = 0
    failed: int = 0
    rejected: int = 0
    dropped: int = 0
    commands: int = 0
    solve_us: list[float] = field(default_factory=list)
    busy_us: list[float] = field(default_factory=list)  # a worker's time per request it served, µs (Tally.busy)

    def add(self, count: Count, keep_solves: int | None = None) -> None:
        """Add one event; with ``keep_solves``, the oldest half of the solve times goes once there are more."""
        self.requests += count.requests
        self.reached += count.verdict == "reached"
        self.unreachable += count.verdict == "unreachable"
        self.timed_out += count.verdict == "timed_out"
        self.failed += count.verdict == "failed"
        self.rejected += count.rejected
        self.dropped += count.dropped
        self.commands += count.commands
        if count.solve_us is not None:
            keep_newest(self.solve_us, count.solve_us, keep_solves)

    def as_dict(self) -> dict[str, Any]:
        times = np.array(self.solve_us) if self.solve_us else np.zeros(1)
        busy = np.array(self.busy_us) if self.busy_us else np.zeros(1)
        return {
            "requests": self.requests, "reached": self.reached, "unreachable": self.unreachable,
            "timed_out": self.timed_out, "failed": self.failed,
            "rejected": self.rejected, "dropped": self.dropped, "commands": self.commands,
            "solve_us_p50": float(np.percentile(times, 50)), "solve_us_p99": float(np.percentile(times, 99)),
            "busy_us_p50": float(np.percentile(busy, 50)), "busy_us_p99": float(np.percentile(busy, 99)),
            "busy_us_max": float(busy.max()),
        }


class Tally:
    """The totals since start and the current summary window: each event is added to both in one call."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # events come from both workers and Zenoh's callback threads
        self.totals = Counters()
        self._window = Counters()

    def add(self, count: Count) -> None:
        with self._lock:
            self.totals.add(count, keep_solves=KEEP_SOLVE_TIMES)
            self._window.add(count)

    def busy(self, us: float) -> None:
        """A worker's time for one request it served, µs: from taking it (from Zenoh's channel, or the query queue)
        to its answer sent and its records handed to the recorder (the newest :data:`KEEP_SOLVE_TIMES` kept)."""
        with self._lock:
            keep_newest(self.totals.busy_us, us, KEEP_SOLVE_TIMES)

    def as_dict(self) -> dict[str, Any]:
        with self._lock:
            return self.totals.as_dict()

    def dropped(self) -> int:
        with self._lock:
            return self.totals.dropped

    def take_window(self) -> Counters:
        with self._lock:
            window, self._window = self._window, Counters()
        return window
