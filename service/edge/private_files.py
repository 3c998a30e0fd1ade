"""Files only their owner may read, written so that a planted link cannot redirect them.

Secrets (a site's keys and passwords), recordings (every target and command of a procedure) and the runtime
identity file are created owner-only (0600, folders 0700), under a name nobody can guess beforehand, with
``O_NOFOLLOW | O_EXCL``, then renamed into place.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import BinaryIO


def write_private(path: Path, text: str | bytes) -> None:
    """``path`` written afresh, readable by its owner only (0600), never through a link: the text goes to a new file
    of a random name (``O_EXCL | O_NOFOLLOW``: a link planted there is refused), renamed into place (a link planted
    at ``path`` itself is replaced, its target untouched)."""
    data = text.encode() if isinstance(text, str) else text
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def private_folder(path: Path) -> Path:
    """``path`` made if missing, owner only (0700), with any parent it lacks; an existing one is tightened, a link
    refused."""
    if path.is_symlink():
        raise OSError(f"{path}: a symbolic link; refusing to keep secrets through it")
    if not path.parent.exists():
        private_folder(path.parent)  # each folder it makes is owner-only, the parents too
    path.mkdir(exist_ok=True, mode=0o700)
    os.chmod(path, 0o700)
    return path


def create_private(path: Path) -> BinaryIO:
    """A new file at ``path`` for writing, owner-only (0600); never an existing file or a link.

    :raises FileExistsError: when anything (a file, a link) is at ``path`` already.
    """
    return os.fdopen(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600), "wb")
