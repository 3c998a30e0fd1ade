"""The service's threads carry their names to the operating system, where the benchmark reads them."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import pytest

from service.edge.thread_names import TARGETS, name_os_thread, named


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the OS names of threads are read from /proc")
def test_a_named_thread_is_named_for_the_os_and_runs_its_target():
    seen: dict[str, str] = {}

    def run() -> None:
        seen["comm"] = Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text().strip()

    thread = threading.Thread(target=named(TARGETS, run))
    thread.start()
    thread.join()
    assert seen["comm"] == TARGETS
    long = threading.Thread(target=lambda: seen.update(
        ok=str(name_os_thread("x" * 40)),
        comm=Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text().strip()))
    long.start()
    long.join()
    assert seen["ok"] == "True" and seen["comm"] == "x" * 15  # cut to what the kernel keeps
