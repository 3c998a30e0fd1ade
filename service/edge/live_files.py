"""Which recordings are live: a file being written belongs to its writer, and no other process touches it.

A writer holds an exclusive ``flock`` on its open file from before the file appears under its name until it closes
it; the kernel releases it when the writer closes the file or dies in any way (``SIGKILL`` included), so a file
whose lock can be taken has no writer left. Several services may share one recordings folder: each start repairs
only the unfinished files whose writer is gone (:func:`service.edge.mcap_files.repair`), and retention never removes a
file another service is writing (:mod:`service.edge.retention`).
"""

from __future__ import annotations

import errno
import fcntl
import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, Protocol

from service.edge.private_files import create_private


class HasFileno(Protocol):
    def fileno(self) -> int: ...


class LiveRecording(OSError):
    """A recording another process is writing (its lock is held)."""

    def __init__(self, path: Path) -> None:
        super().__init__(errno.EBUSY, "being written by another process", str(path))


def hold(f: HasFileno) -> None:
    """Take the writer's lock on an open file (at once, or raise :class:`BlockingIOError`)."""
    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)


def create_held(path: Path, opener: Callable[[Path], BinaryIO] | None = None) -> BinaryIO:
    """``path`` created for writing and locked before it appears under its name: made as ``<name>.opening``,
    locked, then linked to its name (the lock is the inode's), so that no other process ever sees it unlocked.

    :param opener: opens a new path for writing (:func:`~service.edge.private_files.create_private` by default:
        owner-only, never a link; tests inject faults there).
    :raises FileExistsError: when ``path`` exists already (it is never replaced: it may be another's live file).
    """
    opening = path.with_name(path.name + ".opening")
    f = (opener or create_private)(opening)
    try:
        hold(f)
        try:
            os.link(opening, path)  # unlike a rename, fails where the name is taken
        except FileExistsError:
            raise
        except OSError as err:  # a file system without hard links (some network shares): check, then rename
            if err.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
                raise
            if path.exists():
                raise FileExistsError(errno.EEXIST, "exists", str(path)) from None
            os.rename(opening, path)
    except BaseException:
        f.close()
        raise
    finally:
        opening.unlink(missing_ok=True)
    return f


def is_live(path: Path) -> bool:
    """Whether another process holds ``path``'s writer lock (a file that is gone, or cannot be opened, is not)."""
    try:
        with path.open("rb") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
            return False
    except OSError:
        return False
