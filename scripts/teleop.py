"""Teleoperation with position priority: a 6-DOF master's stream, off the instrument's set, followed over Zenoh.

    python scripts/teleop.py [--targets 500] [--seed 0] [--out DIR] [-- SERVE OPTIONS]

A master console commands six degrees of freedom; the five-joint instrument has five, so its poses lie off
the instrument's set of reachable poses. Here the master's stream is a slow random walk of the instrument's
joints (each pose reachable), each pose then turned 1–10° off about a slowly wandering axis (the offset
sweeps the range and back every 250 targets): what an operator's wrist does that the instrument cannot.

The service runs as its own process on a loopback port (``service/tools/spawn.py``), recording to a temporary
folder. The stream is sent twice, as ``solve`` queries one after the other, each from the last commanded
configuration (no seed: the service's own teleoperation start):

- ``"priority": "position"`` with ``allow_approximate``: the tip where the master puts it, the orientation as
  close as the instrument allows there;
- the default ``pose`` goal (the trade-off), for contrast: its best efforts, and whether they were commanded.

For each: the share with the position within 0.01 mm, the share commanded, the position and orientation
errors, the orientation against the bounded optimum at that position (scipy SLSQP, as ``endo-ik eval --goal
position_priority``), the pointing and roll parts the results report, and the query round trip. The
recording is then replayed and checked (``endo-ik replay --check``'s functions): every request must replay
identical and check clean. Exit code 1 when one does not, or when a priority target missed its position.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from service.core.kinematics import Array, Instrument
from service.core.rotations import matrix_from_rotvec, quaternion_from_matrix
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.wire import ENCODING, pack
from service.tools import spawn as harness
from service.tools.goals_eval import best_orientation_at_position
from service.tools.replay import ReplaySolvers, ReplayTolerance, replay

KEY = f"{DEFAULT_PREFIX}/{DEFAULT_INSTRUMENT}"
MOVE_SIGMA = (0.2, 0.01, 0.01, 0.01, 0.01)  # per target, mm then rad: endo-ik bench service's teleoperation move


def master_stream(inst: Instrument, n: int, seed: int) -> tuple[Array, Array, Array]:
    """``n`` master poses ``(n, 4, 4)``, the joint vectors they come from ``(n, J)``, and how far each is turned
    off the instrument's set, degrees ``(n,)``."""
    rng = np.random.default_rng(seed)
    sigma = np.array([MOVE_SIGMA[0] if t == "prismatic" else MOVE_SIGMA[1] for t in inst.joint_types])
    q = inst.clamp(inst.random_q(rng) * 0.5)
    axis = rng.normal(size=3)
    qs, poses, off = [], [], []
    for k in range(n):
        q = inst.clamp(q + rng.normal(0.0, sigma))
        axis = axis / np.linalg.norm(axis) + rng.normal(0.0, 0.05, size=3)
        angle = 5.5 - 4.5 * np.cos(2 * np.pi * k / 250)
        T = inst.fk(q).copy()
        T[:3, :3] = matrix_from_rotvec(axis / np.linalg.norm(axis) * np.radians(angle)) @ T[:3, :3]
        qs.append(q.copy())
        poses.append(T)
        off.append(angle)
    return np.array(poses), np.array(qs), np.array(off)


def follow(session: zenoh.Session, poses: Array, priority: str, tag: str) -> tuple[list[dict[str, Any]], list[float]]:
    """Each pose as a ``solve`` query, in order; the IKResults and the round trips (ms)."""
    results, trips = [], []
    for k, T in enumerate(poses):
        request = {"id": f"{tag}-{k}", "position": T[:3, 3].tolist(),
                   "orientation": quaternion_from_matrix(T[:3, :3]).tolist(), "priority": priority,
                   "allow_approximate": priority == "position"}
        t0 = time.perf_counter_ns()
        replies = list(session.get(f"{KEY}/solve", payload=pack(request), encoding=ENCODING, timeout=10.0))
        trips.append((time.perf_counter_ns() - t0) / 1e6)
        reply = replies[0] if replies else None
        if reply is None or reply.ok is None:
            raise RuntimeError(f"{tag}-{k}: no answer")
        results.append(msgpack.unpackb(reply.ok.payload.to_bytes()))
    return results, trips


def summary(inst: Instrument, results: list[dict[str, Any]], trips: list[float], poses: Array, qs: Array,
            optimum: bool) -> dict[str, float]:
    pos = np.array([r["position_error_mm"] for r in results])
    ori = np.array([r["orientation_error_deg"] for r in results])
    out = {
        "position within 0.01 mm (%)": 100 * float(np.mean(pos <= 0.01)),
        "commanded (%)": 100 * float(np.mean([r["commanded"] for r in results])),
        "reached (%)": 100 * float(np.mean([r["status"] == "reached" for r in results])),
        "position error mm, median": float(np.median(pos)),
        "position error mm, p95": float(np.percentile(pos, 95)),
        "orientation error °, median": float(np.median(ori)),
        "pointing error °, median": float(np.median([r["pointing_error_deg"] for r in results])),
        "roll error °, median": float(np.median([r["roll_error_deg"] for r in results])),
        "round trip ms, p50": float(np.percentile(trips, 50)),
        "round trip ms, p99": float(np.percentile(trips, 99)),
    }
    if optimum:
        best = []
        for r, T, q in zip(results, poses, qs, strict=True):
            value = best_orientation_at_position(inst, T, [q, np.array(r["q"])])
            best.append(np.nan if value is None else value)
        b = np.array(best)
        hit = (pos <= 0.01) & np.isfinite(b)
        out["optimum at that position °, median"] = float(np.median(b[hit]))
        out["orientation / optimum, ratio of medians"] = float(np.median(ori[hit]) / np.median(b[hit]))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write teleop.md here")
    parser.add_argument("serve", nargs="*", help="options passed to endo-ik serve (after --)")
    args = parser.parse_args(argv)
    inst = Instrument.default()
    poses, qs, off = master_stream(inst, args.targets, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        service = harness.start(Path(tmp) / "recordings", *args.serve)
        try:
            with zenoh.open(harness.client_config(service.port)) as session:
                priority = follow(session, poses, "position", "priority")
                pose = follow(session, poses, "pose", "pose")
        finally:
            harness.stop(service)
        report = replay(sorted((Path(tmp) / "recordings").glob("*.mcap")), ReplaySolvers(), ReplayTolerance(),
                        check=False)
        checked = replay(sorted((Path(tmp) / "recordings").glob("*.mcap")), None, ReplayTolerance(), check=True)
    rows = {"position priority": summary(inst, *priority, poses, qs, True),
            "pose (default)": summary(inst, *pose, poses, qs, False)}
    lines = [f"Teleoperation: {args.targets} master poses (seed {args.seed}), turned {off.min():.1f}–{off.max():.1f}° "
             "off the instrument's set, each a `solve` query over Zenoh from the last commanded configuration.", "",
             "| | " + " | ".join(rows) + " |", "|---|" + "---|" * len(rows)]
    keys = list(rows["position priority"])
    for key in keys:
        cells = [f"{rows[name][key]:.4g}" if key in rows[name] else "–" for name in rows]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    replayed = report.counts()
    lines += ["", f"Replay of the recording: {replayed}; check: {checked.counts()}."]
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "teleop.md").write_text(text)
    missed = rows["position priority"]["position within 0.01 mm (%)"] < 100.0
    clean = not report.regression and not checked.regression
    return 1 if missed or not clean else 0


if __name__ == "__main__":
    sys.exit(main())
