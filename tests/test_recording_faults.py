"""A recording that cannot be written (disk full, folder removed, permission lost, I/O error): reported,
bounded, recovered; fail closed with ``--require-recording``; retention of the folder.

In-process: the recorder with faults injected at its file layer (its opener, ``os.fsync``), and the
retention rule. Against the real service (a child process on loopback): a 3 MiB tmpfs filled by a
ballast file (disk full), the folder removed, and permission and I/O errors injected at the file
layer of the service process (a ``sitecustomize`` on its ``PYTHONPATH`` wraps the recorder's files).
Each cause must show in ``…/status``, ``endo-ik health`` and the ``…/recording`` liveliness token
within 2 s, and go away by itself when the cause does.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from service.core.kinematics import Instrument
from service.edge import retention
from service.edge.config import RecorderConfig, SettingsError
from service.edge.mcap_files import is_finished, read_complete_records
from service.edge.recorder import Recorder
from service.edge.wire import ENCODING, pack, pose_fields
from service.tools.replay import ReplayTolerance, replay
from tests.zenoh_helpers import client, query, start_service, stop_service

KEY = "endo/ik/left"
REPORTED_WITHIN_S = 2.0


def wait_until(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.05)


# -- the recorder alone, faults injected at its file layer ---------------------------------------


class FaultyFile:
    """A file whose writes and flushes raise ``fault`` while it is set."""

    def __init__(self, f, faults: dict) -> None:
        self._f, self._faults = f, faults

    def write(self, data):
        if self._faults.get("write"):
            raise self._faults["write"]
        return self._f.write(data)

    def flush(self):
        if self._faults.get("write"):
            raise self._faults["write"]
        return self._f.flush()

    def __getattr__(self, name):
        return getattr(self._f, name)


def faulty_recorder(folder: Path, faults: dict, **config) -> Recorder:
    rec = Recorder(RecorderConfig(folder, flush_seconds=0.05, **config), {"who": "test"})

    def opener(path: Path):
        if faults.get("open"):
            raise faults["open"]
        return FaultyFile(path.open("wb"), faults)

    rec._opener = opener
    return rec.start()


def groups(paths) -> dict[int, list[str]]:
    """Every recorded request's kinds, by sequence, over the files given."""
    out: dict[int, list[str]] = {}
    for p in paths:
        _, channels, messages, _, _ = read_complete_records(p)
        topics = {c.id: c.topic.rsplit("/", 1)[1] for c in channels}
        for m in messages:
            out.setdefault(m.sequence, []).append(topics[m.channel_id])
    return out


def metadata(path: Path) -> dict[str, dict[str, str]]:
    """A file's metadata records (a file left unfinished too: what it holds)."""
    return {m.name: dict(m.metadata) for m in read_complete_records(path)[3]}


def write_request(rec: Recorder, sequence: int, size: int = 200) -> None:
    for kind in ("request", "start", "joints", "result"):
        rec.write("left", kind, bytes(size), sequence)


def test_a_write_error_is_reported_held_within_its_bound_and_recovered_in_a_file_that_states_the_gap(tmp_path):
    faults: dict = {}
    rec = faulty_recorder(tmp_path, faults, pending_bytes=64 * 1024)
    for s in range(50):
        write_request(rec, s)
    rec.flush()
    first = rec.path
    faults["write"] = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    for s in range(50, 80):
        write_request(rec, s)
    state = wait_until(lambda: (not rec.state.ok) and rec.state, 2.0, "the failure reported")
    assert "disk full" in state.cause and "ENOSPC" in state.cause and state.since_ns is not None
    assert state.file is None and state.failures == 1
    for s in range(80, 1000):  # ~900 KB: far past the bound
        write_request(rec, s)
    rec.drain()  # what was handed over, written (here: held or dropped): the state then counts every record
    state = rec.state
    assert state.bytes_pending <= 64 * 1024 and state.records_pending > 0 and state.records_lost > 0
    assert state.records_lost + state.records_pending == 950 * 4  # every record since the last flush: one or other
    faults.clear()
    wait_until(lambda: rec.state.ok, 2.0, "recovery")
    for s in range(1000, 1010):
        write_request(rec, s)
    rec.close()
    assert rec.state.ok and rec.state.records_lost == state.records_lost and rec.state.failures == 1
    second = rec.files[-1]
    assert second != first and is_finished(second) and not is_finished(first)  # the abandoned one: repaired at start
    gap = metadata(second)["endo_ik.gap"]
    assert gap["records_lost"] == str(state.records_lost) and gap["previous_file"] == first.name
    assert "disk full" in gap["cause"] and int(gap["until_ns"]) > int(gap["since_ns"])
    assert metadata(second)["endo_ik"] == {"who": "test"}
    got = groups([first, second])
    assert all(kinds == ["request", "start", "joints", "result"] for kinds in got.values())  # whole requests only
    assert set(range(50)) <= set(got) and set(range(1000, 1010)) <= set(got)
    assert sum(len(k) for s, k in got.items() if 50 <= s < 1000) == int(gap["records_from_memory"])


def test_permission_lost_at_rotation_and_an_io_error_at_fsync_are_the_same_failure(tmp_path, monkeypatch):
    from service.edge import recorder as recorder_module

    faults: dict = {}
    rec = faulty_recorder(tmp_path, faults, max_bytes=4000)
    faults["open"] = PermissionError(errno.EACCES, os.strerror(errno.EACCES))
    s = 0
    while rec.state.ok and s < 10_000:  # until the next rotation's new file is refused
        write_request(rec, s)
        s += 1
        if s % 20 == 0:
            time.sleep(0.06)
    assert not rec.state.ok and "permission denied" in rec.state.cause and "EACCES" in rec.state.cause
    faults.clear()
    wait_until(lambda: rec.state.ok, 2.0, "recovery from the permission")
    real_fsync = os.fsync

    def fsync(fd):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(recorder_module.os, "fsync", fsync)
    write_request(rec, s + 1)
    wait_until(lambda: not rec.state.ok, 2.0, "the I/O error reported")
    assert "I/O error" in rec.state.cause and rec.state.failures == 2
    monkeypatch.setattr(recorder_module.os, "fsync", real_fsync)
    wait_until(lambda: rec.state.ok, 2.0, "recovery from the I/O error")
    rec.close()
    assert metadata(rec.files[-1])["endo_ik.gap"]["cause"].startswith("I/O error")


def test_a_request_is_handed_over_while_the_writer_waits_on_the_disk(tmp_path, monkeypatch):
    """The target worker never waits on the recording's I/O: while a flush sits in fsync (held here until the test
    lets it go), a request's records are handed over at once; once the disk answers, both requests are in the file,
    whole and in order."""
    from service.edge import recorder as recorder_module

    rec = Recorder(RecorderConfig(tmp_path, flush_seconds=60.0), {}).start()
    in_fsync, disk_answers = threading.Event(), threading.Event()
    real_fsync = os.fsync

    def slow_fsync(fd):
        in_fsync.set()
        disk_answers.wait(10.0)
        real_fsync(fd)

    monkeypatch.setattr(recorder_module.os, "fsync", slow_fsync)
    write_request(rec, 1)
    flushing = threading.Thread(target=rec.flush)
    flushing.start()
    assert in_fsync.wait(5.0)
    handed = threading.Event()
    worker = threading.Thread(target=lambda: (write_request(rec, 2), handed.set()))
    worker.start()
    handed_while_in_fsync = handed.wait(5.0)
    disk_answers.set()
    flushing.join()
    worker.join()
    rec.close()
    assert handed_while_in_fsync
    whole = ["request", "start", "joints", "result"]
    assert groups(rec.files) == {1: whole, 2: whole}


def test_close_while_failing_neither_raises_nor_hangs(tmp_path):
    faults: dict = {}
    rec = faulty_recorder(tmp_path, faults)
    faults["write"] = OSError(errno.EIO, os.strerror(errno.EIO))
    write_request(rec, 1)
    rec.flush()
    assert not rec.state.ok
    rec.close()  # logs the loss; no exception


def test_retention_removes_the_oldest_first_and_never_the_open_file(tmp_path):
    now = time.time()
    files = [retention.FileInfo(tmp_path / f"endo-ik_{k}.mcap", 100, now - 1000 + k) for k in range(6)]
    opened = files[0].path  # the open file is the oldest here (a long, quiet one): kept all the same
    assert retention.to_remove(files, 350, None, now, opened) == [files[1].path, files[2].path, files[3].path]
    assert retention.to_remove(files, None, 997.5, now, opened) == [files[1].path, files[2].path]
    assert retention.to_remove(files, 10_000, None, now, opened) == []
    for f in files:
        f.path.write_bytes(bytes(f.size))
        os.utime(f.path, (f.mtime, f.mtime))
    (tmp_path / "regression").mkdir()
    (tmp_path / "regression" / "session.mcap").write_bytes(bytes(1000))  # not the service's: never touched
    (tmp_path / "notes.mcap").write_bytes(bytes(1000))
    removed = retention.apply(tmp_path, 300, None, files[5].path)
    assert removed == [f.path for f in files[:3]]
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["endo-ik_3.mcap", "endo-ik_4.mcap",
                                                                "endo-ik_5.mcap", "notes.mcap"]


def test_the_recorder_keeps_its_folder_within_keep_bytes_as_it_rotates(tmp_path):
    # Files well above a file's fixed cost (its schemas, repeated in the summary: about 18 KB), filled with
    # incompressible records: what the bound counts is what the disk holds.
    rec = Recorder(RecorderConfig(tmp_path, max_bytes=40_000, flush_seconds=0.05, keep_bytes=200_000), {}).start()
    rng = np.random.default_rng(0)
    for s in range(800):
        for kind in ("request", "start", "joints", "result"):
            rec.write("left", kind, rng.bytes(100), s)
        if s % 10 == 0:
            time.sleep(0.03)
    rec.close()
    on_disk = list(tmp_path.glob("endo-ik_*.mcap"))
    assert len(rec.files) > len(on_disk) >= 2 and rec.files[-1] in on_disk
    assert sum(p.stat().st_size for p in on_disk) <= 200_000  # closing applies the bound (the last file kept)


def test_settings_refuse_a_keep_bound_under_two_rotations():
    with pytest.raises(SettingsError, match="keep_bytes"):
        RecorderConfig(Path("x"), max_bytes=1000, keep_bytes=1500)


# -- the real service ------------------------------------------------------------------------------


@pytest.fixture
def tmpfs(tmp_path):
    """A 3 MiB tmpfs (unmounted afterwards)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(folder: Path) -> Path:
    """A ballast file that takes every free byte of ``folder``'s file system."""
    ballast = folder / "ballast"
    # unbuffered: a write the disk cannot take whole leaves nothing behind for close() to flush (and fail on)
    with ballast.open("wb", buffering=0) as f:
        try:
            while True:
                f.write(bytes(64 * 1024))
        except OSError as err:
            assert err.errno == errno.ENOSPC
    return ballast


def targets(n: int, seed: int = 0) -> list[bytes]:
    """``n`` small moves of a teleoperation stream (ids ``t-<k>``)."""
    inst = Instrument.default()
    rng = np.random.default_rng(seed)
    q = inst.clamp(inst.random_q(rng) * 0.5)
    out = []
    for k in range(n):
        q = inst.clamp(q + rng.normal(0, [0.05, 0.0025, 0.0025, 0.0025, 0.0025]))
        T = inst.fk(q)
        out.append(pack({"id": f"t-{k}", **pose_fields(T)}))
    return out


class Stream:
    """Targets put at ``rate`` from a thread until stopped."""

    def __init__(self, session: zenoh.Session, rate: float = 500.0) -> None:
        self.payloads = targets(4000)
        self.pub = session.declare_publisher(f"{KEY}/target", encoding=ENCODING)
        self.stop = threading.Event()
        self.sent = 0
        self.rate = rate
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0 = time.perf_counter()
        while not self.stop.is_set():
            wait = t0 + self.sent / self.rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            self.pub.put(self.payloads[self.sent % len(self.payloads)])
            self.sent += 1

    def __enter__(self) -> Stream:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(timeout=5)


def status(session: zenoh.Session) -> dict:
    ok, body = query(session, f"{KEY}/status", b"", timeout=5.0)
    assert ok
    return body


def token(session: zenoh.Session) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(f"{KEY}/recording", timeout=1.0))


def health(port: int, capsys) -> tuple[int, str]:
    from service.cli import main

    capsys.readouterr()
    code = main(["health", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "2"])
    return code, capsys.readouterr().out.strip()


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def assert_reported(session: zenoh.Session, port: int, capsys, began: float, words: str) -> dict:
    """Status, token and health all say the recording fails, within 2 s of ``began``; the status's field."""
    rec = wait_until(lambda: (lambda r: (not r["ok"]) and r)(status(session)["recording"]), REPORTED_WITHIN_S,
                     f"status says the recording fails ({words})")
    assert words in rec["cause"], rec
    wait_until(lambda: not token(session), REPORTED_WITHIN_S - (time.monotonic() - began) + 0.3,
               "the recording token gone")
    assert time.monotonic() - began <= REPORTED_WITHIN_S + 0.3
    code, out = health(port, capsys)
    assert code != 0 and out.startswith("unhealthy: recording fails") and words in out, out
    return rec


def assert_recovered(session: zenoh.Session, port: int, capsys, timeout: float = 5.0) -> dict:
    rec = wait_until(lambda: (lambda r: r["ok"] and r)(status(session)["recording"]), timeout, "recovery")
    wait_until(lambda: token(session), 2.0, "the recording token back")
    code, out = health(port, capsys)
    assert code == 0 and out.startswith("healthy"), out
    return rec


def check_files(folder: Path, replay_too: bool = False) -> None:
    """Every file left checks clean (and, asked, replays with no regression): up to the gap."""
    paths = sorted(folder.glob("endo-ik_*.mcap"))
    report = replay(paths, None, ReplayTolerance(), check=True)
    assert not report.check_problems, report.text()
    if replay_too:
        from service.solvers.policy import PolicySolver

        report = replay(paths, PolicySolver.load(), ReplayTolerance(), check=False)
        assert not report.regression, report.text()


def test_disk_full_fails_closed_with_require_recording_and_serves_again_when_space_returns(tmpfs, tmp_path, capsys):
    svc = start_service(tmp_path, "--require-recording", "--rotate-mb", "1", recordings=tmpfs)
    try:
        with client(svc.port) as (session, _joints, results):
            ok, body = query(session, f"{KEY}/solve", targets(1, seed=5)[0])
            assert ok and body["status"] == "reached"
            assert status(session)["recording"]["ok"] and token(session)
            with Stream(session, rate=200.0):
                time.sleep(1.0)
                began = time.monotonic()
                ballast = fill(tmpfs)
                rec = assert_reported(session, svc.port, capsys, began, "disk full")
                assert "ENOSPC" in rec["cause"]
                rss_failing = rss_mib(svc.proc.pid)
                ok, body = query(session, f"{KEY}/solve", targets(1, seed=6)[0])
                assert not ok and body["status"] == "rejected" and "recording impossible" in body["message"]
                assert "--require-recording" in body["message"]
                n = len(results.raw)
                results.wait_for(lambda ms: len(ms) > n + 20)
                tail = results.messages[n + 5:]
                assert tail and all(m["status"] == "rejected" and "recording" in m["message"] for m in tail)
                time.sleep(3.0)
                assert rss_mib(svc.proc.pid) - rss_failing < 10.0
                ballast.unlink()
                rec = assert_recovered(session, svc.port, capsys)
                assert rec["failures"] == 1
                n = len(results.raw)
                results.wait_for(lambda ms: len(ms) > n + 50)
                assert all(m["status"] != "rejected" for m in results.messages[n + 20:])
            ok, body = query(session, f"{KEY}/solve", targets(1, seed=7)[0])
            assert ok and body["status"] == "reached"
    finally:
        code = stop_service(svc)
    assert svc.proc.returncode == 0, svc.log()
    assert code < 2.5
    log = svc.log()
    assert log.count("recording fails:") == 1 and "Traceback" not in log, log  # once, not a traceback a flush
    assert "recording recovered" in log
    gaps = [metadata(p).get("endo_ik.gap") for p in sorted(tmpfs.glob("endo-ik_*.mcap")) if is_finished(p)]
    gap = next(g for g in gaps if g)
    assert "disk full" in gap["cause"]
    check_files(tmpfs, replay_too=True)


def test_a_removed_folder_is_reported_and_recording_resumes_when_it_is_back_serving_all_along(tmp_path, capsys):
    folder = tmp_path / "recordings"
    settings = tmp_path / "settings.json"
    settings.write_text('{"recorder": {"pending_bytes": 262144}}')
    svc = start_service(tmp_path, "--settings", str(settings), recordings=folder)
    try:
        with client(svc.port) as (session, _joints, results):
            with Stream(session):
                time.sleep(1.0)
                began = time.monotonic()
                shutil.rmtree(folder)
                assert_reported(session, svc.port, capsys, began, "missing")
                rss_failing = rss_mib(svc.proc.pid)
                time.sleep(4.0)  # ~2000 targets, ~8000 records: past the 256 KiB bound
                rec = status(session)["recording"]
                assert rec["bytes_pending"] <= 262144 and rec["records_lost"] > 0, rec
                assert rss_mib(svc.proc.pid) - rss_failing < 10.0
                n = len(results.raw)
                results.wait_for(lambda ms: len(ms) > n + 50)  # served all along (the default)
                assert all(m["status"] == "reached" for m in results.messages[n:])
                time.sleep(1.0)
                assert not status(session)["recording"]["ok"]  # not recreated by the service
                folder.mkdir()
                assert_recovered(session, svc.port, capsys)
    finally:
        stop_service(svc)
    assert svc.proc.returncode == 0, svc.log()
    files = sorted(folder.glob("endo-ik_*.mcap"))
    assert len(files) == 1 and is_finished(files[0])
    gap = metadata(files[0])["endo_ik.gap"]
    assert "missing" in gap["cause"] and int(gap["records_lost"]) > 0
    check_files(folder)


SHIM = textwrap.dedent('''
    """Test only: faults at the file layer of the recorder, read from $ENDO_IK_TEST_FAULT_FILE."""
    import errno
    import os

    if os.environ.get("ENDO_IK_TEST_FAULT_FILE"):
        from pathlib import Path

        import service.edge.recorder as recorder

        FLAG = Path(os.environ["ENDO_IK_TEST_FAULT_FILE"])
        CODES = {"eio": errno.EIO, "eacces": errno.EACCES}

        def fault():
            try:
                code = CODES.get(FLAG.read_text().strip())
            except OSError:
                return None
            if code is None:
                return None
            return (PermissionError if code == errno.EACCES else OSError)(code, os.strerror(code))

        class Faulty:
            def __init__(self, f):
                self._f = f

            def write(self, data):
                if (err := fault()) is not None:
                    raise err
                return self._f.write(data)

            def flush(self):
                if (err := fault()) is not None:
                    raise err
                return self._f.flush()

            def __getattr__(self, name):
                return getattr(self._f, name)

        def opener(path):
            err = fault()
            if err is not None and err.errno == errno.EACCES:
                raise err
            return Faulty(path.open("wb"))

        init = recorder.Recorder.__init__

        def patched(self, *args, **kwargs):
            init(self, *args, **kwargs)
            self._opener = opener

        recorder.Recorder.__init__ = patched
''')


def test_permission_lost_and_io_errors_at_the_file_layer_are_reported_and_recovered(tmp_path, capsys, monkeypatch):
    shim = tmp_path / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text(SHIM)
    flag = tmp_path / "fault"
    flag.write_text("")
    monkeypatch.setenv("ENDO_IK_TEST_FAULT_FILE", str(flag))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(shim), str(Path.cwd()), os.environ.get("PYTHONPATH", "")]))
    folder = tmp_path / "recordings"
    svc = start_service(tmp_path, recordings=folder)
    try:
        with client(svc.port) as (session, _joints, results):
            with Stream(session, rate=200.0):
                for fault, words in (("eacces", "permission denied"), ("eio", "I/O error")):
                    time.sleep(0.5)
                    began = time.monotonic()
                    flag.write_text(fault)
                    assert_reported(session, svc.port, capsys, began, words)
                    n = len(results.raw)
                    results.wait_for(lambda ms, n=n: len(ms) > n + 20)  # the default: served while failing
                    flag.write_text("")
                    assert_recovered(session, svc.port, capsys)
            assert status(session)["recording"]["failures"] == 2
            began = time.monotonic()
            flag.write_text("eio")  # and a stop while it fails: finished as far as it can be, exit 0
            assert_reported(session, svc.port, capsys, began, "I/O error")
    finally:
        took = stop_service(svc)
    assert svc.proc.returncode == 0 and took < 2.5, svc.log()
    assert "stopping while recording fails" in svc.log()
    flag.write_text("")
    causes = [metadata(p)["endo_ik.gap"]["cause"] for p in sorted(folder.glob("endo-ik_*.mcap"))
              if "endo_ik.gap" in metadata(p)]
    assert any("permission denied" in c for c in causes) and any("I/O error" in c for c in causes), causes
    check_files(folder)


def test_require_recording_refuses_to_start_with_less_free_space_than_one_rotation(tmpfs, tmp_path):
    done = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--recordings", str(tmpfs),
                           "--require-recording", "--listen", "tcp/127.0.0.1:0"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "less than one rotation" in done.stderr and "Traceback" not in done.stderr, done


def test_status_payload_carries_the_recording_field():
    from service.edge.messages import status_reply
    from service.edge.recording_state import RecordingState

    body = msgpack.unpackb(status_reply("left", "m", {"requests": 1}, RecordingState(file="x.mcap").as_dict()))
    assert body["recording"] == {"ok": True, "cause": None, "since_ns": None, "records_lost": 0,
                                 "records_pending": 0, "bytes_pending": 0, "failures": 0, "file": "x.mcap"}


def test_by_default_a_start_with_less_free_space_than_one_rotation_is_warned_and_served(tmp_path, caplog):
    rec = Recorder(RecorderConfig(tmp_path, max_bytes=2**60), {})
    with caplog.at_level("WARNING", logger="endo_ik.recorder"):
        rec.start()
    rec.close()
    assert any("less than one rotation" in r.getMessage() for r in caplog.records)
    with pytest.raises(SettingsError, match="less than one rotation"):
        Recorder(RecorderConfig(tmp_path, max_bytes=2**60, require_recording=True), {}).start()


def test_the_heap_trim_runs_where_the_c_library_has_it():
    from service.edge.memory import trim

    assert isinstance(trim(), bool)  # glibc: malloc_trim(0); elsewhere a no-op that says False
