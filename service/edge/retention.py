"""Retention of the recordings folder: a bound by size and by age, oldest files removed first, never the open one.

:func:`to_remove` is the rule (pure: files in, files out); :func:`apply` reads the folder and removes what
the rule says, except a file another service is writing (:mod:`service.edge.live_files`). Only the service's own
files count (``endo-ik_*.mcap`` directly in the folder): a
regression set in a subfolder, or anything else kept there, is never touched.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

from service.edge.live_files import is_live

log = logging.getLogger("endo_ik.recorder")
PATTERN = "endo-ik_*.mcap"


@dataclass(frozen=True)
class FileInfo:
    """A recording: its path, size (bytes) and last modification (s since the Unix epoch)."""

    path: Path
    size: int
    mtime: float


def to_remove(files: list[FileInfo], keep_bytes: int | None, keep_seconds: float | None, now: float,
              open_path: Path | None) -> list[Path]:
    """The files to remove, oldest (last modified) first: every one older than ``keep_seconds``, then the
    oldest until the folder's total (the open file included) is within ``keep_bytes``. Never ``open_path``."""
    ordered = sorted(files, key=lambda f: (f.mtime, f.path.name))
    total = sum(f.size for f in ordered)
    out: list[Path] = []
    for f in ordered:
        if f.path == open_path:
            continue
        too_old = keep_seconds is not None and now - f.mtime > keep_seconds
        too_much = keep_bytes is not None and total > keep_bytes
        if too_old or too_much:
            out.append(f.path)
            total -= f.size
    return out


def listing(folder: Path) -> list[FileInfo]:
    out = []
    for p in folder.glob(PATTERN):
        try:
            st = p.stat()
        except OSError:
            continue  # removed meanwhile
        out.append(FileInfo(p, st.st_size, st.st_mtime))
    return out


def apply(folder: Path, keep_bytes: int | None, keep_seconds: float | None, open_path: Path | None) -> list[Path]:
    """Remove what :func:`to_remove` says; returns what was removed (each removal logged)."""
    if keep_bytes is None and keep_seconds is None:
        return []
    removed = []
    for path in to_remove(listing(folder), keep_bytes, keep_seconds, time.time(), open_path):
        if is_live(path):  # another service on this folder is writing it
            continue
        try:
            size = path.stat().st_size
            os.unlink(path)
        except OSError as err:
            log.warning("retention: cannot remove %s: %s", path, err)
            continue
        removed.append(path)
        log.info("retention: removed %s (%.1f MiB)", path.name, size / 2**20)
    return removed
