"""Give the heap's free memory back to the system, so that the service's RSS follows what it uses.

The recorder compresses a chunk a second (zstd buffers of a few hundred KiB, freed at once) while Zenoh's
and the workers' threads allocate beside it; glibc keeps such freed memory in its per-thread arenas,
and the RSS then creeps up without a leak (measured with ``scripts/soak.py``: +12 MiB over 30 minutes
of a 500 Hz stream, decelerating; flat with a trim every 30 s). :func:`trim` is ``malloc_trim(0)``
where the C library has it (glibc), else nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable

TRIM_SECONDS = 30.0  # how often the service trims (app.serve's loop)


def _malloc_trim() -> Callable[[int], int] | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    fn = getattr(libc, "malloc_trim", None)
    if fn is None:
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


_TRIM = _malloc_trim()


def trim() -> bool:
    """Return free heap memory to the system; whether any was (``False`` too where there is no malloc_trim)."""
    return bool(_TRIM(0)) if _TRIM is not None else False
