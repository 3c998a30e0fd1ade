"""Drive the real service through a scripted session and keep its recording as the regression set.

    python scripts/record_regression_set.py [--out recordings/regression]

The session (fixed seed): reachable targets by put and by query, from the last command, a seed and a
measured joint state; unreachable targets with and without allow_approximate; master poses off the
instrument's set; a request of every goal kind (position, position priority, pose); every kind of bad input
of tests/wire_examples.py; a teleoperation stream of 300 small moves put as fast as possible (the
service conflates it: drops are recorded); requests with a deadline, cut short and met. When a model is
retrained, run this again and read
`endo-ik replay` of the old set against the new model: that diff is what a reviewer reads.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from service.core.kinematics import Instrument
from service.core.rotations import matrix_from_rotvec
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.wire import ENCODING, pack, pose_fields
from service.tools import spawn as harness

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the bad inputs are the tests' catalogue
from tests.wire_examples import BAD

KEY = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"  # the service's default instrument

INST = Instrument.default()


def target(rid: str, q: np.ndarray, **extra: object) -> bytes:
    return pack({"id": rid, **pose_fields(INST.fk(q)), **extra})


def session_script(session: zenoh.Session, robot: zenoh.Session, key: str) -> dict[str, int]:
    """The scripted session: requests from a console's ``session``, joint states from the ``robot``'s (the only
    user whose joint state the service accepts)."""
    rng = np.random.default_rng(2026)
    results: list[dict] = []
    session.declare_subscriber(f"{key}/result", lambda s: results.append(msgpack.unpackb(s.payload.to_bytes())))
    time.sleep(0.3)

    def solve(payload: bytes) -> None:
        list(session.get(f"{key}/solve", payload=payload, encoding=ENCODING, timeout=30.0))

    def put_and_wait(payload: bytes, rid: str) -> None:
        session.put(f"{key}/target", payload, encoding=ENCODING)
        deadline = time.monotonic() + 30
        while not any(r.get("id") == rid for r in results) and time.monotonic() < deadline:
            time.sleep(0.005)

    for i in range(10):
        put_and_wait(target(f"reach-put-{i}", INST.random_q(rng)), f"reach-put-{i}")
    for i in range(10):
        solve(target(f"reach-query-{i}", INST.random_q(rng)))
    for i in range(5):
        solve(target(f"reach-seed-{i}", INST.random_q(rng), seed=INST.random_q(rng).tolist()))
    robot.put(f"{key}/joint_state", msgpack.packb({"q": INST.random_q(rng).tolist()}))
    time.sleep(0.2)
    for i in range(3):
        solve(target(f"reach-measured-{i}", INST.random_q(rng)))
    robot.put(f"{key}/joint_state", msgpack.packb({"q": [99.0, 0, 0, 0, 0]}))  # refused: outside the limits
    for i in range(5):
        solve(target(f"far-{i}", INST.random_q(rng) * 1.2))
    for i in range(5):
        solve(target(f"far-approx-{i}", INST.random_q(rng) * 1.2, allow_approximate=True))
    for i in range(3):  # master poses off the instrument's set: a pose goal's best effort, split into components
        q_off = INST.random_q(rng)
        T = INST.fk(q_off)
        T[:3, :3] = T[:3, :3] @ matrix_from_rotvec(np.radians(3.0 * (i + 1)) * np.array([1.0, 0.0, 0.0]))
        solve(pack({"id": f"off-set-{i}", **pose_fields(T), "seed": q_off.tolist(), "allow_approximate": True}))
    # every goal kind: the shipped model solves pose goals only, so these are refused by name
    solve(pack({"id": "goal-position", "position": INST.fk(INST.random_q(rng))[:3, 3].tolist()}))
    solve(target("goal-priority", INST.random_q(rng), priority="position"))
    solve(target("goal-pose", INST.random_q(rng), priority="pose"))
    for _name, payload, _field, _fragment in BAD:
        solve(payload)
    session.put(f"{key}/target", BAD[0][1], encoding=ENCODING)
    q = INST.random_q(rng)
    put_and_wait(target("teleop-start", q), "teleop-start")
    for i in range(300):  # a teleoperation stream, faster than the service solves: conflated
        q = INST.clamp(q + rng.normal(0, [0.05, 0.003, 0.003, 0.003, 0.003]))
        session.put(f"{key}/target", target(f"teleop-{i}", q), encoding=ENCODING)
        time.sleep(0.0005)
    put_and_wait(target("teleop-end", q), "teleop-end")
    # deadlines: best efforts cut short (timed_out; the first commanded), a reachable target within its deadline
    for i in range(3):
        solve(target(f"deadline-far-{i}", INST.random_q(rng) * 1.2, deadline_us=30.0, allow_approximate=i == 0))
    solve(target("deadline-met", INST.random_q(rng), deadline_us=1e5))
    time.sleep(0.5)
    return {"results": len(results)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("recordings/regression"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        # raw channels only: the viewer channels are derived (endo-ik replay --export-foxglove makes them)
        service = harness.start(Path(tmp) / "rec", "--log-level", "warning", "--viz", "off")
        try:
            with zenoh.open(harness.client_config(service.port)) as session, \
                    zenoh.open(harness.client_config(service.port, "robot")) as robot:
                stats = session_script(session, robot, KEY)
        finally:
            harness.stop(service)
        files = sorted((Path(tmp) / "rec").glob("*.mcap"))
        assert len(files) == 1, files
        args.out.mkdir(parents=True, exist_ok=True)
        for old in args.out.glob("*.mcap"):
            old.unlink()
        dest = args.out / "session.mcap"
        shutil.copy(files[0], dest)
    print(f"wrote {dest} ({dest.stat().st_size} bytes, {stats['results']} results)")


if __name__ == "__main__":
    main()
