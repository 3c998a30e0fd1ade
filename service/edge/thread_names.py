"""The service's threads named for the operating system, so that ``top -H``, ``py-spy`` and ``/proc/PID/task/*/comm``
show which of them spends what (a name given to Python's ``threading`` stays inside Python): ``endo-ik bench service
--rate`` splits the service's CPU per target by these names (:func:`service.tools.stream.thread_cpu_s`)."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from collections.abc import Callable
from functools import cache, wraps

TARGETS = "ik-targets"  # each instrument's target worker
QUERIES = "ik-queries"  # each instrument's solve-query worker
RECORDER = "ik-recorder"  # the recorder's writer
VIZ = "ik-viz"  # the live viewer channels' thread
_PR_SET_NAME = 15  # linux/prctl.h
_MAX_BYTES = 15  # the kernel keeps 16 bytes, the last a NUL


@cache
def _libc() -> ctypes.CDLL | None:
    """The C library, found and loaded once (``find_library`` may run ``ldconfig``); ``None`` off Linux or where it
    does not load."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


def name_os_thread(name: str) -> bool:
    """Name the calling thread ``name`` for the operating system (Linux: ``prctl(PR_SET_NAME)``, cut to 15 bytes);
    whether it was named (elsewhere, or where the C library refuses, it is not, and nothing else changes)."""
    libc = _libc()
    if libc is None:
        return False
    try:
        return int(libc.prctl(_PR_SET_NAME, name.encode()[:_MAX_BYTES], 0, 0, 0)) == 0
    except AttributeError:  # a C library without prctl
        return False


def named(name: str, run: Callable[[], None]) -> Callable[[], None]:
    """``run`` as a thread's target that first names its thread ``name`` (:func:`name_os_thread`)."""

    @wraps(run)
    def target() -> None:
        name_os_thread(name)
        run()

    return target
