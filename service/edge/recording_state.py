"""The recording's health, one value: what the node reads for ``…/status``, the ``…/recording`` liveliness
token and the ``--require-recording`` rule, and what ``endo-ik health`` judges.

Pure (no I/O): :class:`~service.edge.recorder.Recorder` replaces its :class:`RecordingState` whenever it
changes, so a reader takes one consistent snapshot without a lock.
"""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass, replace
from typing import Any


@dataclass(frozen=True)
class RecordingState:
    """:param ok: records reach the disk (flushed and fsynced every flush period).
    :param cause: why not (``None`` while ok): the error and the file or folder it concerns.
    :param since_ns: when the current failure began (ns since the Unix epoch; ``None`` while ok).
    :param records_lost: records that never reached a file, since start (dropped past the pending bound,
        or in a file that was removed).
    :param records_pending: records held in memory while failing, written to the next file on recovery.
    :param bytes_pending: their size (bytes, with a per-record overhead; bounded by ``pending_bytes``).
    :param failures: failures since start (each one ends with a new file whose ``endo_ik.gap`` metadata
        says what was lost).
    :param file: the file being written (its name), ``None`` while failing.
    """

    ok: bool = True
    cause: str | None = None
    since_ns: int | None = None
    records_lost: int = 0
    records_pending: int = 0
    bytes_pending: int = 0
    failures: int = 0
    file: str | None = None

    def failing(self, cause: str, now_ns: int) -> RecordingState:
        """This state after a failure of ``cause`` at ``now_ns`` (a failure already under way keeps its start)."""
        if not self.ok:
            return replace(self, cause=cause)
        return replace(self, ok=False, cause=cause, since_ns=now_ns, failures=self.failures + 1, file=None)

    def recovered(self, file: str) -> RecordingState:
        return replace(self, ok=True, cause=None, since_ns=None, records_pending=0, bytes_pending=0, file=file)

    def failing_for_s(self, now_ns: int) -> float:
        """Seconds since the failure began (0 while ok)."""
        return 0.0 if self.since_ns is None else max(0.0, (now_ns - self.since_ns) / 1e9)

    def describe(self, now_ns: int) -> str:
        """One line for people: ``recording to X`` or why it fails, since when, what is lost and pending."""
        if self.ok:
            return f"recording to {self.file}" + (f" ({self.records_lost} records lost before)"
                                                  if self.records_lost else "")
        return (f"recording fails for {self.failing_for_s(now_ns):.0f} s: {self.cause}; {self.records_lost} records "
                f"lost, {self.records_pending} pending ({self.bytes_pending / 1024:.0f} KiB)")

    def as_dict(self) -> dict[str, Any]:
        """The ``recording`` field of the ``…/status`` payload."""
        return {"ok": self.ok, "cause": self.cause, "since_ns": self.since_ns, "records_lost": self.records_lost,
                "records_pending": self.records_pending, "bytes_pending": self.bytes_pending,
                "failures": self.failures, "file": self.file}


def cause_of(err: BaseException, where: object) -> str:
    """A failure's cause in one line: ``disk full (ENOSPC: No space left on device): recordings/x.mcap``."""
    if isinstance(err, OSError) and err.errno is not None:
        kind = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.EACCES: "permission denied",
                errno.EPERM: "permission denied", errno.ENOENT: "folder or file missing", errno.EIO: "I/O error",
                errno.EROFS: "read-only file system"}.get(err.errno, "write error")
        name = errno.errorcode.get(err.errno, str(err.errno))
        return f"{kind} ({name}: {err.strerror or os.strerror(err.errno)}): {where}"
    return f"write error ({type(err).__name__}: {err}): {where}"
