"""The real service as a subprocess, a real Zenoh session on loopback, real MCAP files."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from service.core.kinematics import Instrument, orientation_error_deg, position_error_mm
from service.edge.mcap_files import is_finished, read_complete_records
from service.edge.wire import check_schema, pack, pose_fields
from tests.wire_examples import BAD
from tests.zenoh_helpers import client, client_config, query, start_service, stop_service

INST = Instrument.default()


def target_msg(rid, q, **extra) -> dict:
    return {"id": rid, **pose_fields(INST.fk(np.asarray(q, dtype=float))), **extra}


def read_recording(folder: Path) -> list[tuple[str, int, bytes]]:
    """``(topic, sequence, data)`` of every message in every file of ``folder``, file by file."""
    out = []
    for path in sorted(folder.glob("*.mcap")):
        with path.open("rb") as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
                out.append((channel.topic, message.sequence, message.data))
    return out


def poll(probe, timeout: float = 20.0, every: float = 0.02):
    """``probe()`` until it returns something truthy (returned), at most ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not (value := probe()):
        if time.monotonic() > deadline:
            raise TimeoutError(f"condition not met within {timeout} s")
        time.sleep(every)
    return value


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = start_service(tmp_path_factory.mktemp("svc"))
    yield svc
    stop_service(svc)


def check_sent(commands: list[dict], result: dict) -> None:
    """Everything the service sends: schema-valid, q finite and inside the limits, errors as q gives."""
    check_schema("ik_result", result)
    for c in commands:
        check_schema("joint_command", c)
        q = np.array(c["q"])
        assert np.all(np.isfinite(q)) and INST.within_limits(q)


def test_a_target_put_yields_joint_commands_then_the_result(service):
    rng = np.random.default_rng(1)
    with client(service.port) as (session, joints, results):
        for i in range(3):
            q_goal = INST.random_q(rng)
            msg = target_msg(f"put-{i}", q_goal)
            session.put("endo/ik/left/target", pack(msg), encoding="application/msgpack")
            res = results.wait_for(lambda ms, rid=msg["id"]: any(m["id"] == rid for m in ms))
            result = next(m for m in res if m["id"] == msg["id"])
            # published before the result, on another key: delivered to another callback, maybe later
            joints.wait_for(lambda ms, rid=msg["id"]: any(m["id"] == rid and m["final"] for m in ms))
            commands = [c for c in joints.messages if c["id"] == msg["id"]]
            check_sent(commands, result)
            assert result["status"] == "reached", result["message"]
            assert result["commanded"] and commands and commands[-1]["final"]
            assert [c["final"] for c in commands].count(True) == 1
            np.testing.assert_allclose(commands[-1]["q"], result["q"])
            T = INST.fk(np.array(result["q"]))
            T_goal = INST.fk(q_goal)
            assert result["position_error_mm"] == pytest.approx(float(position_error_mm(T, T_goal)), abs=1e-9)
            assert result["orientation_error_deg"] == pytest.approx(float(orientation_error_deg(T, T_goal)), abs=1e-9)
            assert result["position_error_mm"] <= 0.01 and result["orientation_error_deg"] <= 0.01
            # consecutive path steps move at most one policy step
            steps = np.array([c["q"] for c in commands])
            if len(steps) > 1:
                assert np.all(np.abs(np.diff(steps, axis=0)) <= np.array([1.0, 0.05, 0.05, 0.05, 0.05]) + 1e-9)


def test_the_same_target_by_query_yields_the_result_and_the_next_solve_starts_from_it(service):
    q_goal = np.array([12.0, 0.3, -0.2, 0.4, 0.1])
    with client(service.port) as (session, joints, _results):
        ok, reply = query(session, "endo/ik/left/solve", pack(target_msg("q-1", q_goal)))
        assert ok and reply["status"] == "reached" and reply["id"] == "q-1"
        joints.wait_for(lambda ms: any(m["id"] == "q-1" and m["final"] for m in ms))
        check_sent([c for c in joints.messages if c["id"] == "q-1"], reply)
        ok, again = query(session, "endo/ik/left/solve", pack(target_msg("q-2", q_goal)))
        assert ok and again["start_source"] == "last_command"
        np.testing.assert_allclose(again["q_start"], reply["q"])
        # the target is at the tip now: only the final q is commanded
        commands = joints.wait_for(lambda ms: any(m["id"] == "q-2" and m["final"] for m in ms))
        assert len([c for c in commands if c["id"] == "q-2"]) == 1


def test_a_seed_is_the_start_and_a_joint_state_beats_the_last_command(service):
    q_goal = np.array([8.0, -0.3, 0.2, 0.1, -0.2])
    with client(service.port) as (session, _, _):
        ok, r = query(session, "endo/ik/left/solve", pack(target_msg("s-1", q_goal, seed=[5.0, 0.1, 0.1, 0.1, 0.1])))
        assert ok and r["start_source"] == "seed" and r["q_start"] == [5.0, 0.1, 0.1, 0.1, 0.1]
        with zenoh.open(client_config(service.port, "robot")) as robot:  # only the robot reports joint states
            robot.put("endo/ik/left/joint_state", msgpack.packb({"q": [3.0, 0.0, 0.0, 0.0, 0.0]}))
        # the joint state travels on another key: solve again until it has arrived (a seed-less solve
        # before then starts from the last command)
        def solved_from_the_joint_state() -> dict | None:
            ok, reply = query(session, "endo/ik/left/solve", pack(target_msg("s-2", q_goal)))
            assert ok
            return reply if reply["start_source"] == "joint_state" else None

        r = poll(solved_from_the_joint_state, every=0.0)  # each try is a round trip already
        assert r["start_source"] == "joint_state" and r["q_start"] == [3.0, 0.0, 0.0, 0.0, 0.0]


def test_an_unreachable_target_is_not_commanded_unless_approximation_is_allowed(service):
    q_far = np.array([24.0, 1.05, 1.05, -1.05, 1.0])  # 20 % past the limits
    with client(service.port) as (session, joints, _):
        ok, r = query(session, "endo/ik/left/solve", pack(target_msg("u-1", q_far)))
        assert ok and r["status"] == "unreachable" and not r["commanded"]
        assert INST.within_limits(np.array(r["q"]))
        ok, r2 = query(session, "endo/ik/left/solve", pack(target_msg("u-2", q_far, allow_approximate=True)))
        assert ok and r2["status"] == "unreachable" and r2["commanded"]
        joints.wait_for(lambda ms: any(m["id"] == "u-2" and m["final"] for m in ms))
        assert not [c for c in joints.messages if c["id"] == "u-1"]


@pytest.mark.parametrize(("case", "payload", "field", "fragment"), BAD, ids=[b[0] for b in BAD])
def test_each_bad_input_is_refused_by_name_and_the_next_request_is_served(service, case, payload, field, fragment):
    with client(service.port) as (session, joints, _results):
        ok, reply = query(session, "endo/ik/left/solve", payload)
        assert not ok, reply
        check_schema("ik_result", reply)
        assert reply["status"] == "rejected" and reply["q"] is None
        assert reply["message"].startswith(field) and fragment in reply["message"]
        ok, good = query(session, "endo/ik/left/solve", pack(target_msg(f"after-{case}", [10.0, 0, 0, 0, 0])))
        assert ok and good["status"] == "reached"
        assert not [c for c in joints.messages if c["id"] is None]


def test_a_bad_put_is_answered_on_result_and_moves_nothing(service):
    with client(service.port) as (session, joints, results):
        bad = target_msg("bad-put", [10.0, 0, 0, 0, 0])
        bad["orientation"] = [0.0, 0.0, 2.0, 0.0]
        session.put("endo/ik/left/target", pack(bad))
        msgs = results.wait_for(lambda ms: any(m["id"] == "bad-put" for m in ms))
        r = next(m for m in msgs if m["id"] == "bad-put")
        assert r["status"] == "rejected" and "orientation" in r["message"] and "norm 2" in r["message"]
        # one publisher sends the joint commands in order: once the next request's final command is here,
        # any command of the bad put would be too
        session.put("endo/ik/left/target", pack(target_msg("good-put", [10.0, 0.1, 0.1, 0.1, 0.1])))
        commands = joints.wait_for(lambda ms: any(m["id"] == "good-put" and m["final"] for m in ms))
        assert not [c for c in commands if c["id"] == "bad-put"]


def test_the_recording_holds_every_request_and_everything_the_client_received(tmp_path):
    svc = start_service(tmp_path)
    sent: list[bytes] = []
    rng = np.random.default_rng(3)
    try:
        with client(svc.port) as (session, joints, results):
            for i in range(6):
                data = pack(target_msg(f"rec-{i}", INST.random_q(rng)))
                sent.append(data)
                session.put("endo/ik/left/target", data)
                results.wait_for(lambda ms, rid=f"rec-{i}": any(m["id"] == rid for m in ms))
            bad = b"\x93\x01\x02"  # a msgpack array, not a map
            sent.append(bad)
            session.put("endo/ik/left/target", bad)
            answered = results.wait_for(lambda ms: any(m["status"] == "rejected" for m in ms))
            for res in answered:  # joint commands travel on another key: wait for each request's final one
                if res["commanded"]:
                    joints.wait_for(lambda ms, rid=res["id"]: any(m["id"] == rid and m["final"] for m in ms))
            got_joints, got_results = list(joints.raw), list(results.raw)
    finally:
        took = stop_service(svc)
    assert took < 2.0, f"SIGTERM took {took:.2f} s"
    assert svc.proc.returncode == 0
    files = sorted(svc.recordings.glob("*.mcap"))
    assert files and all(is_finished(p) for p in files)
    records = read_recording(svc.recordings)
    by_topic: dict[str, list[bytes]] = {}
    for topic, _, data in records:
        by_topic.setdefault(topic, []).append(data)
    assert by_topic["/endo_ik/left/request"] == sent
    assert by_topic["/endo_ik/left/joints"] == got_joints
    assert by_topic["/endo_ik/left/result"] == got_results
    assert len(by_topic["/endo_ik/left/start"]) == 6
    rejected = [msgpack.unpackb(d) for d in by_topic["/endo_ik/left/rejected"]]
    assert len(rejected) == 1 and rejected[0]["field"] == "payload"
    with files[0].open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["endo_ik"]["model.left"].startswith("policy-")
    assert "instrument_description" in meta["endo_ik"]


def test_a_kill_9_mid_session_leaves_the_file_readable_to_its_last_flush_and_a_restart_repairs_it(tmp_path):
    svc = start_service(tmp_path)
    rng = np.random.default_rng(4)
    def flushed_ids() -> list:
        files = sorted(svc.recordings.glob("*.mcap"))
        if not files:
            return []
        _, channels, messages, _, _ = read_complete_records(files[0])
        topics = {c.id: c.topic for c in channels}
        return [msgpack.unpackb(m.data)["id"] for m in messages if topics.get(m.channel_id) == "/endo_ik/left/result"]

    try:
        with client(svc.port) as (session, joints, results):
            for i in range(5):
                session.put("endo/ik/left/target", pack(target_msg(f"k-{i}", INST.random_q(rng))))
                results.wait_for(lambda ms, rid=f"k-{i}": any(m["id"] == rid for m in ms))
            poll(lambda: len(flushed_ids()) >= 5)  # the periodic flush has put everything so far on disk
            session.put("endo/ik/left/target", pack(target_msg("k-late", [10.0, 0.1, 0.1, 0.1, 0.1])))
            joints.wait_for(lambda ms: any(m["id"] == "k-late" for m in ms))  # killed mid-request
    finally:
        stop_service(svc, sig=signal.SIGKILL)
    files = sorted(svc.recordings.glob("*.mcap"))
    assert len(files) == 1 and not is_finished(files[0])
    restarted = start_service(tmp_path, recordings=svc.recordings)
    stop_service(restarted)
    assert "repaired unfinished recording" in restarted.log()
    first = files[0]
    assert is_finished(first)
    with first.open("rb") as f:
        records = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages()]
    ids = [msgpack.unpackb(d)["id"] for t, d in records if t == "/endo_ik/left/result"]
    assert ids[:5] == [f"k-{i}" for i in range(5)]


@pytest.mark.slow  # it compiles every kernel from nothing (about 40 s)
def test_ready_means_every_kernel_a_request_can_reach_is_compiled(tmp_path, monkeypatch):
    """On a fresh clone (an empty compiled-kernel cache) nothing compiles after the ready line: a compile writes
    the cache, and the first best effort, position goal and position priority write nothing to it. (Before the
    warm-up covered every path, the first best effort after ready compiled for 5-9 s.)"""
    cache = tmp_path / "numba-cache"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    svc = start_service(tmp_path, timeout_s=300.0)  # it compiles before it listens
    try:
        compiled = sorted(p.name for p in cache.rglob("*") if p.is_file())
        assert compiled, "the service compiled nothing into NUMBA_CACHE_DIR before ready"
        requests = [target_msg("far", [0, 0, 0, 0, 0]) | {"position": [12.0, 0.0, 50.0]},
                    {"id": "position", "position": [3.0, 2.0, 55.0]},
                    target_msg("priority", [9.0, 0.2, -0.1, 0.1, 0.1], priority="position"),
                    target_msg("polished", [9.0, 0.2, -0.1, 0.1, 0.1], seed=[1.0, 0, 0, 0, 0])]
        with client(svc.port) as (session, _joints, _results):
            for request in requests:
                ok, reply = query(session, "endo/ik/left/solve", pack(request))
                assert ok and reply["status"] in ("reached", "unreachable"), reply
                assert reply["id"] != "far" or reply["status"] == "unreachable"
    finally:
        stop_service(svc)
    assert sorted(p.name for p in cache.rglob("*") if p.is_file()) == compiled


def test_two_services_share_a_folder_and_a_kill_9_of_one_loses_neither_ones_requests(tmp_path):
    """A live file belongs to its writer: the second service's start leaves the first one's open file alone (it
    used to "repair" it, and the first moved to a new file); once the first is killed, the next start repairs it."""
    folder = tmp_path / "recordings"
    rng = np.random.default_rng(5)
    first = start_service(tmp_path, recordings=folder)
    second = None
    sent: dict[str, list[str]] = {"first": [], "second": []}

    def solve_on(svc, who: str, count: int) -> None:
        with client(svc.port) as (session, _joints, _results):
            for _ in range(count):
                rid = f"{who}-{len(sent[who])}"
                ok, reply = query(session, "endo/ik/left/solve", pack(target_msg(rid, INST.random_q(rng))))
                assert ok and reply["id"] == rid
                sent[who].append(rid)

    try:
        solve_on(first, "first", 3)
        second = start_service(tmp_path, recordings=folder)
        solve_on(first, "first", 3)
        solve_on(second, "second", 3)
        time.sleep(0.5)  # both flush (0.2 s): what the first has answered is on disk before it dies
    finally:
        stop_service(first, sig=signal.SIGKILL)
    try:
        solve_on(second, "second", 3)
        third = start_service(tmp_path, recordings=folder)  # the first's writer is gone: its file is repaired
        stop_service(third)
    finally:
        if second is not None:
            stop_service(second)
    assert "repaired" not in second.log() and "recording fails" not in first.log() + second.log()
    assert "left to it" in second.log()  # it saw the first's live file and let it be
    assert "repaired unfinished recording" in third.log()
    files = sorted(folder.glob("*.mcap"))
    assert len(files) == 3 and all(is_finished(p) for p in files)  # one file each, all complete now
    answered = [msgpack.unpackb(d)["id"] for t, _, d in read_recording(folder) if t == "/endo_ik/left/result"]
    assert sorted(answered) == sorted(sent["first"] + sent["second"])
    from service.cli import main

    assert main(["replay", "--check", str(folder)]) == 0


def test_a_stream_of_targets_is_conflated_and_every_drop_is_recorded(tmp_path):
    svc = start_service(tmp_path)
    n = 200
    try:
        with client(svc.port) as (session, _, results):
            for i in range(n):
                session.put("endo/ik/left/target", pack(target_msg(f"c-{i}", [12.0, 0.4, 0.4, -0.4, 0.3])))
            results.wait_for(lambda ms: any(m["id"] == f"c-{n - 1}" for m in ms))
            answered = {m["id"] for m in results.messages}
            ok, status = query(session, "endo/ik/left/status", b"")
    finally:
        stop_service(svc)
    assert ok and status["dropped"] > 0
    assert status["dropped"] + len(answered) == n
    dropped = [(seq, msgpack.unpackb(d)) for t, seq, d in read_recording(svc.recordings) if t.endswith("/dropped")]
    assert len(dropped) == status["dropped"]
    assert dropped[-1][1]["dropped_total"] == status["dropped"]


def test_two_instruments_serve_side_by_side(tmp_path):
    svc = start_service(tmp_path, "--instrument", "left", "--instrument", "right")
    try:
        for name in ("left", "right"):
            with client(svc.port, instrument=name) as (session, _, _):
                ok, r = query(session, f"endo/ik/{name}/solve", pack(target_msg(name, [10.0, 0.1, 0.1, 0.1, 0.1])))
                assert ok and r["instrument"] == name and r["status"] == "reached"
    finally:
        stop_service(svc)


def test_the_readmes_plain_zenoh_client_works_against_the_service(tmp_path):
    """The README's client imports nothing of ours: run it as written (on this test's port)."""
    import re
    import subprocess
    import sys

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    block = next(b for b in blocks if "import json, subprocess, threading, msgpack, zenoh" in b)
    assert "import service" not in block and "from service" not in block and "endo_ik" not in block
    svc = start_service(tmp_path)
    try:
        code = block.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{svc.port}")
        import os

        env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    finally:
        stop_service(svc)
    assert out.returncode == 0, out.stderr
    assert "'status': 'reached'" in out.stdout and "'id': 'hello'" in out.stdout
