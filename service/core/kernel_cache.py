"""Where numba keeps the compiled kernels: one folder per version of the sources they compile from.

numba keys a cached kernel by its own file's stamp alone: a kernel that calls kernels of other files keeps its
compiled copy of them when only their files change, and then runs the old code without a word (the fused loop
ran the policy step of a former layout after ``kernels/loop.py`` and ``kernels/layout.py`` changed and
``solvers/fused.py`` did not). So every kernel of the project is cached under a folder named by a hash of all the
sources a kernel may compile from (``service/core``, ``service/solvers``): a change to any of them compiles afresh.
The folder is ``$NUMBA_CACHE_DIR/<hash>`` (the image's, a test's), else ``service/__pycache__/kernels/<hash>`` in
the source tree, where the folders of former sources are removed.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numba

SERVICE = Path(__file__).resolve().parents[1]
SOURCES = ("core", "solvers")  # every module with a kernel, and every module whose constants a kernel freezes


def sources_hash() -> str:
    """A hash of every Python source of :data:`SOURCES` (their paths and bytes), 16 hex digits."""
    digest = hashlib.sha256()
    for folder in SOURCES:
        for path in sorted((SERVICE / folder).rglob("*.py")):
            digest.update(path.relative_to(SERVICE).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def configure() -> Path:
    """Point numba's cache at this version's folder (before any kernel is decorated) and return it."""
    given = os.environ.get("NUMBA_CACHE_DIR")
    base = Path(given) if given else SERVICE / "__pycache__" / "kernels"
    folder = base / sources_hash()
    if not given and base.is_dir():  # the source tree's own: the former versions' kernels go
        for other in base.iterdir():
            if other != folder and other.is_dir():
                shutil.rmtree(other, ignore_errors=True)
    numba.config.CACHE_DIR = str(folder)  # type: ignore[attr-defined]  # set at import from the environment
    return folder
