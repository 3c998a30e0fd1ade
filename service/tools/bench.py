"""``endo-ik bench service``: target→result latency over Zenoh beside the bare Zenoh round trip, one run.

The service runs as its own process (started here on a free loopback port unless ``--connect`` names
one). In the same run, one request at a time: ``ping`` gets (answered in the service's Zenoh callback,
no solve: the bare round trip through the same link and process) and target puts timed until their
IKResult arrives on ``…/result``, for teleoperation-sized moves and for random targets.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from service.core.kinematics import Instrument
from service.edge.config import DEFAULT_INSTRUMENT, DEFAULT_PREFIX
from service.edge.site import existing_local_site
from service.edge.wire import ENCODING, pack, pose_fields
from service.edge.zenoh_config import client_config, zenoh_config
from service.tools import spawn as harness
from service.tools import stream

IDLE_GAP_S = 1e-3  # the idle measurement's sleep before each solve: a 1 kHz stream's gap
IDLE_N = 300  # its targets, the first of the reachable half


class _Results:
    """The ``…/result`` samples in Zenoh's FIFO channel, read by the measuring thread (as the ping's
    replies are: both sides of the comparison receive the same way). A watchdog undeclares the
    subscriber when no awaited result comes within ``timeout_s``, which ends the blocking read."""

    def __init__(self, session: zenoh.Session, key: str, timeout_s: float = 10.0) -> None:
        self.sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(1024))
        self.timeout_s = timeout_s
        self._deadline = 0.0
        self._lock = threading.Lock()
        self._watchdog = threading.Thread(target=self._watch, daemon=True)
        self._closed = False
        self._watchdog.start()

    def _watch(self) -> None:
        while not self._closed:
            time.sleep(0.2)
            with self._lock:
                late = self._deadline and time.monotonic() > self._deadline
            if late:
                self.sub.undeclare()
                return

    def wait_for(self, rid: str) -> dict:
        with self._lock:
            self._deadline = time.monotonic() + self.timeout_s
        try:
            while True:
                msg = msgpack.unpackb(self.sub.handler.recv().payload.to_bytes())
                if msg.get("id") == rid:
                    return dict(msg)
        except zenoh.ZError:
            raise TimeoutError(f"no result for {rid} within {self.timeout_s} s") from None
        finally:
            with self._lock:
                self._deadline = 0.0

    def close(self) -> None:
        self._closed = True


def _percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"n": len(a), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "p99.9": float(np.percentile(a, 99.9)), "max": float(a.max())}


def _target(inst: Instrument, q: np.ndarray, rid: str) -> bytes:
    return pack({"id": rid, **pose_fields(inst.fk(q))})


def _move_sigma(inst: Instrument, mm: float, rad: float) -> np.ndarray:
    """Per-joint standard deviation of a small move: ``mm`` for prismatic joints, ``rad`` for the others."""
    return np.array([mm if t == "prismatic" else rad for t in inst.joint_types])


def bench_service(n: int = 300, connect: str | None = None, seed: int = 1, instrument_name: str = DEFAULT_INSTRUMENT,
                  prefix: str = DEFAULT_PREFIX, serve_args: tuple[str, ...] = (),
                  instrument: Instrument | None = None) -> dict[str, Any]:
    """Measure; returns the numbers (µs) that :func:`service_table` prints. ``instrument``: the served
    instrument's kinematics (default Table I), to make its targets."""
    inst = instrument or Instrument.default()
    service = None
    tmp = tempfile.TemporaryDirectory()
    if connect is None:
        service = harness.start(Path(tmp.name) / "recordings", "--log-level", "warning", *serve_args,
                                flush_seconds=1.0)
        connect = harness.loopback(service.port)
    key = f"{prefix}/{instrument_name}"
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    try:
        site = existing_local_site()  # the local demo's console, which the service it starts admits
        config = zenoh_config("client", connect=(connect,), config_file=site.client_config("console")) if site \
            else client_config(connect)
        with zenoh.open(config) as session:
            results = _Results(session, f"{key}/result")
            targets = session.declare_publisher(f"{key}/target", encoding=ENCODING)
            querier = session.declare_querier(f"{key}/ping", timeout=5.0)
            time.sleep(0.5)
            for _ in range(20):  # warm-up: connections, caches
                list(querier.get(payload=b"x"))
            ping = []
            for _ in range(n):
                t0 = time.perf_counter_ns()
                replies = list(querier.get(payload=b"x"))
                ping.append((time.perf_counter_ns() - t0) / 1e3)
                assert replies and replies[0].ok is not None
            out["zenoh_round_trip_us"] = _percentiles(ping)

            def put_and_wait(q: np.ndarray, rid: str) -> tuple[float, dict]:
                payload = _target(inst, q, rid)
                t0 = time.perf_counter_ns()
                targets.put(payload)
                result = results.wait_for(rid)
                return (time.perf_counter_ns() - t0) / 1e3, result

            for case in ("teleoperation", "random"):
                latency, solve, statuses = [], [], []
                q = inst.random_q(rng)
                put_and_wait(q, f"{case}-warm")
                for i in range(n):
                    if case == "teleoperation":  # a small move from where the instrument is
                        q = inst.clamp(q + rng.normal(0, _move_sigma(inst, 0.2, 0.01)))
                    else:
                        q = inst.random_q(rng)
                    dt, result = put_and_wait(q, f"{case}-{i}")
                    latency.append(dt)
                    solve.append(result["solve_time_us"])
                    statuses.append(result["status"])
                out[f"{case}_target_to_result_us"] = _percentiles(latency)
                out[f"{case}_solve_us"] = _percentiles(solve)
                out[f"{case}_reached"] = statuses.count("reached") / len(statuses)
            results.close()
    finally:
        if service is not None:
            harness.stop(service)
        tmp.cleanup()
    out["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                      "cpus": os.cpu_count()}
    return out


def bench_stream(rate_hz: float = 1000.0, seconds: float = 60.0, connect: str | None = None, seed: int = 0,
                 instrument_name: str = DEFAULT_INSTRUMENT, prefix: str = DEFAULT_PREFIX,
                 serve_args: tuple[str, ...] = (), instrument: Instrument | None = None,
                 echo_seconds: float | None = None, recordings: Path | None = None) -> dict[str, Any]:
    """``endo-ik bench service --rate``: targets along smooth paths of the instrument at ``rate_hz`` for ``seconds``
    (:mod:`service.tools.stream`), first through the bare Python Zenoh echo, then through the echo that conflates as
    the service does (what conflation alone drops on this machine), then to the service (started here,
    recording to ``recordings`` or a temporary folder, unless ``connect`` names one: then its CPU is not measured),
    from the same client in the same run.

    :returns: the numbers :func:`stream_table` prints: per side p50, p99, p99.9 and max of target → answer (µs),
        sent, answered, unanswered, the answering process's CPU per target (all of it, and in its Zenoh runtime's
        threads and its own), and the service's count of targets it dropped (conflated).
    """
    inst = instrument or Instrument.default()
    path = stream.smooth_path(inst, max(1, round(rate_hz * seconds)), rate_hz, seed)
    payloads = stream.target_payloads(inst, path)
    echo_payloads = payloads[:max(1, round(rate_hz * (seconds if echo_seconds is None else echo_seconds)))]
    out: dict[str, Any] = {"rate_hz": rate_hz, "seconds": seconds, "instrument": instrument_name}
    for side, conflate in (("echo", False), ("echo_conflating", True)):
        echo = stream.start_echo(harness.free_port(), conflate=conflate)
        try:
            with zenoh.open(client_config(echo.endpoint)) as session:
                out[side] = stream.stream(session, stream.ECHO_IN, stream.ECHO_OUT, echo_payloads, rate_hz,
                                          pid=echo.proc.pid).summary()
        finally:
            echo.stop()
    service = None
    tmp = tempfile.TemporaryDirectory()
    if connect is None:
        service = harness.start(recordings or Path(tmp.name) / "recordings", "--log-level", "warning", *serve_args,
                                log_path=Path(tmp.name) / "service.log")
        connect = harness.loopback(service.port)
    key = f"{prefix}/{instrument_name}"
    try:
        site = existing_local_site()
        config = zenoh_config("client", connect=(connect,), config_file=site.client_config("console")) if site \
            else client_config(connect)
        with zenoh.open(config) as session:
            before = _status(session, key)
            out["service"] = stream.stream(session, f"{key}/target", f"{key}/result", payloads, rate_hz,
                                           pid=service.proc.pid if service is not None else None).summary()
            after = _status(session, key)
            out["service"]["dropped_by_service"] = int(after.get("dropped", 0)) - int(before.get("dropped", 0))
            out["service"]["solve_us_p50"] = after.get("solve_us_p50")
            out["service"]["busy_us"] = {q: after.get(f"busy_us_{q}") for q in ("p50", "p99", "max")}
    finally:
        if service is not None:
            records = _recorded_requests(service, key)
            harness.stop(service)
            out["service"]["requests_recorded"] = records()
        tmp.cleanup()
    out["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                      "cpus": os.cpu_count()}
    return out


def _status(session: zenoh.Session, key: str) -> dict[str, Any]:
    replies = list(session.get(f"{key}/status", timeout=5.0))
    return dict(msgpack.unpackb(replies[0].ok.payload.to_bytes())) if replies and replies[0].ok is not None else {}


def _recorded_requests(service: harness.ServiceProcess, key: str) -> Any:
    """A function that, once the service has stopped, counts the ``request`` records of its recordings."""
    from service.edge.mcap_files import read_complete_records

    instrument = key.rsplit("/", 1)[1]

    def count() -> int:
        n = 0
        for path in sorted(service.recordings.glob("*.mcap")):
            _, channels, messages, _, _ = read_complete_records(path)
            requests = {c.id for c in channels if c.topic == f"/endo_ik/{instrument}/request"}
            n += sum(m.channel_id in requests for m in messages)
        return n

    return count


def stream_table(r: dict[str, Any]) -> str:
    """The stream bench's table (µs), the service beside the bare echo, and the ratios."""
    e, s = r["echo"], r["service"]
    c = r.get("echo_conflating")
    by_echo = f" (the conflating echo, no work per target: {c['unanswered']} of {c['sent']})" if c else ""
    busy = s.get("busy_us") or {}
    lines = [f"Target stream at {r['rate_hz']:g} Hz for {r['seconds']:g} s along smooth paths of the instrument, one "
             "client, in one run: the bare Python Zenoh echo, the echo that conflates as the service does (Zenoh's "
             "FIFO channel, one worker that republishes only the newest waiting payload: what conflation alone drops), "
             "then `endo-ik serve` (recording).", "",
             "| | sent | answered | not answered | p50 µs | p99 µs | p99.9 µs | max µs | CPU µs/target: all | "
             "Zenoh threads | the rest | of it: the target worker | the recorder |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    sides = [("bare Python Zenoh echo", e), *((("the echo, conflating", c),) if c else ()),
             ("endo-ik serve, target → IKResult", s)]
    for name, x in sides:
        parts = " | ".join(f"{x.get(f'cpu_us_per_target_{part}', float('nan')):.0f}" if x is not e else "–"
                           for part in ("targets", "recorder"))
        lines.append(f"| {name} | {x['sent']} | {x['answered']} | {x['unanswered']} ({x['unanswered_pct']:.2f} %) | "
                     f"{x['p50']:.0f} | {x['p99']:.0f} | {x['p99.9']:.0f} | {x['max']:.0f} | "
                     f"{x['cpu_us_per_target']:.0f} | {x.get('cpu_us_per_target_zenoh', float('nan')):.0f} | "
                     f"{x.get('cpu_us_per_target_service', float('nan')):.0f} | {parts} |")
    lines += ["", f"service / echo: p50 {s['p50'] / e['p50']:.2f}×, p99 {s['p99'] / e['p99']:.2f}×, p99.9 "
                  f"{s['p99.9'] / e['p99.9']:.2f}×; dropped by the service (conflated) {s.get('dropped_by_service')}"
                  f"{by_echo}; "
                  f"requests recorded {s.get('requests_recorded', '–')} of {s['sent']}; solve p50 in the service "
                  f"{s.get('solve_us_p50') or float('nan'):.0f} µs; the target worker busy per target (taken → "
                  f"answered, records handed over) p50 {busy.get('p50') or float('nan'):.0f} µs, p99 "
                  f"{busy.get('p99') or float('nan'):.0f}, max {busy.get('max') or float('nan'):.0f}; puts behind "
                  f"schedule: echo {e['late_puts']}, service {s['late_puts']}."]
    return "\n".join(lines) + "\n"


def service_table(r: dict[str, Any]) -> str:
    rows = [("bare Zenoh round trip (ping get)", r["zenoh_round_trip_us"])]
    for case in ("teleoperation", "random"):
        rows.append((f"{case}: target put → IKResult received", r[f"{case}_target_to_result_us"]))
        rows.append((f"{case}: solve inside the service", r[f"{case}_solve_us"]))
    lines = ["| measured (one request at a time) | n | p50 µs | p99 µs | max µs | p50 / round trip |",
             "|---|---|---|---|---|---|"]
    rt = r["zenoh_round_trip_us"]["p50"]
    for name, s in rows:
        lines.append(f"| {name} | {s['n']} | {s['p50']:.0f} | {s['p99']:.0f} | {s['max']:.0f} | {s['p50'] / rt:.1f} |")
    for case in ("teleoperation", "random"):
        over = r[f"{case}_target_to_result_us"]["p50"] - r[f"{case}_solve_us"]["p50"]
        lines.append(f"\n{case}: target→result p50 − solve p50 = {over:.0f} µs "
                     f"({over / rt:.1f} bare round trips); reached {100 * r[f'{case}_reached']:.1f} %")
    return "\n".join(lines) + "\n"


def write(results: dict[str, Any], table: str, out: Path | None, name: str = "bench_service") -> None:
    print(table)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / f"{name}.json").write_text(json.dumps(results, indent=2) + "\n")
        (out / f"{name}.md").write_text(table)


def machine_jitter(solver: Any, target2base: np.ndarray, q_start: np.ndarray, n: int = 1000) -> dict[str, float]:
    """One target solved ``n`` times: the same work each time, so its p99 / p50 is the machine's, not the solver's."""
    solver.solve(target2base, q_start)
    times = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        solver.solve(target2base, q_start)
        times.append((time.perf_counter_ns() - t0) / 1e3)
    return _percentiles(times)


def step_cost(solver: Any, target2base: np.ndarray, q_start: np.ndarray, n: int = 20000) -> dict[str, float]:
    """What one policy step costs, in parts (µs, the mean of ``n``): the onnxruntime call as the fused loop makes it
    (the C API from a kernel, or the binding's pre-bound ``IOBinding``: ``onnxruntime_path``), the compiled step
    kernel (``advance``, called from Python: its dispatch included), and a whole solve's time per step."""
    from service.core.formulation import tolerance_array
    from service.core.kernels.loop import advance, start

    loop = solver.fused
    tols = tolerance_array(solver.formulation, 0.01, 0.01)
    q = solver.instrument.clamp(np.array(q_start, dtype=np.float64))
    target = np.ascontiguousarray(target2base, dtype=np.float64)
    if loop.native is not None:
        from service.solvers.ort_native import ort_run_many

        ort_run_many(loop.native.handles, loop.obs, loop.action, 10)
        t0 = time.perf_counter_ns()
        loop.native.library.check(ort_run_many(loop.native.handles, loop.obs, loop.action, n))
    else:
        run, binding = loop._session.run_with_iobinding, loop._binding
        t0 = time.perf_counter_ns()
        for _ in range(n):
            run(binding)
    ort_us = (time.perf_counter_ns() - t0) / 1e3 / n
    start(q, target, loop.chain, loop.params, tols, loop._e, loop.obs, loop._state)
    # compiled (or loaded from numba's cache) for a call from Python before the clock starts
    advance(1, q, loop.action, target, loop.chain, loop.params, tols, loop._e, loop.obs, loop.path, loop._state)
    t0 = time.perf_counter_ns()
    for _ in range(n):  # step 1 again and again: the same arithmetic as any step
        advance(1, q, loop.action, target, loop.chain, loop.params, tols, loop._e, loop.obs, loop.path, loop._state)
    kernel_us = (time.perf_counter_ns() - t0) / 1e3 / n
    r = solver.solve(target2base, q_start)
    t0 = time.perf_counter_ns()
    for _ in range(200):
        r = solver.solve(target2base, q_start)
    solve_us = (time.perf_counter_ns() - t0) / 1e3 / 200
    return {"onnxruntime_us": ort_us, "kernel_us": kernel_us, "per_step_us": solve_us / max(r.steps, 1),
            "steps": r.steps, "onnxruntime_path": "C API" if loop.native is not None else "Python binding"}


def bench_prefer(instrument: Instrument, model: Path | None, prefers: list[str], n: int, seed: int
                 ) -> list[dict[str, Any]]:
    """Each preference of ``prefers`` (``endo-ik bench solvers --prefer``): the policy and the Gauss-Newton peer on
    ``n`` reachable poses from starts near them, each with the preference and without, their time and their answers
    against the preference's optimum on every target (:func:`service.tools.prefer_eval.evaluate_prefer`)."""
    from service.solvers.registry import build_solvers
    from service.tools.prefer_eval import evaluate_prefer

    solvers = build_solvers("policy,gn", instrument, model)
    return [evaluate_prefer(solvers, prefer, n, seed, n) for prefer in prefers]  # type: ignore[arg-type]


def bench_solvers(n: int = 2000, seed: int = 1, teleop_n: int = 1000, batch_n: int = 1000,
                  passes: int = 3, instrument: Instrument | None = None, model: Path | None = None) -> dict[str, Any]:
    """Every solver on the same seeded targets of the paper's protocol, one process, one request at a time.

    Each solver goes through the whole target list ``passes`` times; a target's time is the fastest of
    its passes (as ``timeit`` takes the minimum: the solver's own cost, which interruptions only add
    to). Single-pass figures are kept beside: on a shared VM they mix the solver's spread with the
    machine's, which :func:`machine_jitter` measures alone (one target solved 1,000 times). Also: the
    teleoperation case (a small move from the current configuration, which is the start), batch
    throughput (many targets solved at once), and the polish's precision and added time.
    """
    from service.solvers.registry import build_solvers
    from service.solvers.result import pose_errors
    from service.tools.evaluate import make_targets, run_solver

    inst = instrument or Instrument.default()
    targets = make_targets(inst, n, seed)
    solvers = build_solvers("policy,policy+polish,gn,dls,lsq", inst, model)
    out: dict[str, Any] = {"targets": n, "seed": seed, "solvers": {}}
    reach = targets.half == "reachable"
    out["passes"] = passes
    for solver in solvers:
        runs = [run_solver(solver, targets) for _ in range(passes)]
        run = runs[0]
        time_us = np.min([r.time_us for r in runs], axis=0)
        per: dict[str, Any] = {}
        for half, mask in (("reachable", reach), ("scaled", ~reach)):
            pos, ori, t = run.position_error_mm[mask], run.orientation_error_deg[mask], time_us[mask]
            per[half] = {
                "time_us": _percentiles(list(t)),
                "time_us_single_pass": _percentiles(list(run.time_us[mask])),
                "success_0.1mm_0.1deg": float(np.mean((pos <= 0.1) & (ori <= 0.1))),
                "success_0.01mm_0.01deg": float(np.mean((pos <= 0.01) & (ori <= 0.01))),
                "position_error_mm_median": float(np.median(pos)),
                "orientation_error_deg_median": float(np.median(ori)),
                "below_1e-4": float(np.mean((pos < 1e-4) & (ori < 1e-4))),
                "limit_violations": int(run.limit_violations[mask].sum()),
            }
        out["solvers"][solver.name] = per
    first = np.flatnonzero(reach)[0]
    out["machine_jitter"] = machine_jitter(solvers[0], targets.targets2base[first], targets.q_starts[first])
    out["policy_step"] = step_cost(solvers[0], targets.targets2base[first], targets.q_starts[first])
    # teleoperation: the instrument is at q, the target a few mm and degrees away
    rng = np.random.default_rng(seed + 1)
    q_now = inst.random_q(rng, teleop_n)
    q_next = inst.clamp(q_now + rng.normal(0.0, _move_sigma(inst, 0.5, 0.02), size=q_now.shape))
    goals = inst.fk(q_next)
    moves = np.array([pose_errors(inst, a, g) for a, g in zip(q_now, goals, strict=True)])
    out["teleoperation"] = {"move_mm_median": float(np.median(moves[:, 0])),
                            "move_deg_median": float(np.median(moves[:, 1])), "solvers": {}}
    for solver in solvers:
        solver.solve(goals[0], q_now[0])
        times, ok = [], 0
        for g, q0 in zip(goals, q_now, strict=True):
            t0 = time.perf_counter_ns()
            r = solver.solve(g, q0)
            times.append((time.perf_counter_ns() - t0) / 1e3)
            ok += r.status == "reached"
        out["teleoperation"]["solvers"][solver.name] = {"time_us": _percentiles(times), "reached": ok / teleop_n}
    # after an idle millisecond: the service's worker sleeps between targets, and a solve after a sleep finds the
    # caches (and, on a VM, the core) cold; the fast solvers only (DLS and lsq take milliseconds anyway)
    idle_targets = np.flatnonzero(reach)[:IDLE_N]
    out["idle"] = {"gap_ms": IDLE_GAP_S * 1e3, "n": len(idle_targets), "solvers": {}}
    for solver in solvers:
        if solver.name not in ("policy", "gn"):
            continue
        times = []
        for i in idle_targets:
            time.sleep(IDLE_GAP_S)
            t0 = time.perf_counter_ns()
            solver.solve(targets.targets2base[i], targets.q_starts[i])
            times.append((time.perf_counter_ns() - t0) / 1e3)
        out["idle"]["solvers"][solver.name] = {"time_us": _percentiles(times)}
    # the goals below a pose: each solver that serves one, on the same targets (service.tools.goals_eval)
    from service.tools.goals_eval import TOLERANCE, make_goal_targets

    out["goals"] = {}
    for goal in ("position", "position_priority"):
        gt = make_goal_targets(inst, goal, min(teleop_n, 200), seed)  # lsq takes ~0.1 s a goal solve
        per_goal: dict[str, Any] = {}
        for solver in solvers:
            served = getattr(solver, "goals", ("pose",))
            if goal not in served:
                per_goal[solver.name] = {"served": False, "goals": list(served)}
                continue
            peer: Any = solver  # a solver that lists the goal takes it (service.solvers.gauss_newton)
            peer.solve(gt.targets2base[0], gt.q_starts[0], TOLERANCE, goal=goal)
            times, ok = [], 0
            for g, q0 in zip(gt.targets2base, gt.q_starts, strict=True):
                t0 = time.perf_counter_ns()
                r = peer.solve(g, q0, TOLERANCE, goal=goal)
                times.append((time.perf_counter_ns() - t0) / 1e3)
                ok += r.position_error_mm <= TOLERANCE.position_mm
            per_goal[solver.name] = {"served": True, "time_us": _percentiles(times), "position_within": ok / len(times)}
        out["goals"][goal] = per_goal
    # batch throughput
    policy = solvers[0]
    assert hasattr(policy, "solve_batch")
    b = min(batch_n, int(reach.sum()))
    batch: dict[str, float] = {"n": float(b)}
    for label, mask in (("reachable", reach), ("mixed", np.ones(n, dtype=bool))):
        candidates = np.flatnonzero(mask)
        idx = candidates[np.linspace(0, len(candidates) - 1, b).astype(int)]  # spread over both halves
        began = time.perf_counter()
        policy.solve_batch(targets.targets2base[idx], targets.q_starts[idx])
        batch[f"policy_batched_{label}_per_s"] = b / (time.perf_counter() - began)
        for solver in solvers:
            began = time.perf_counter()
            sample = idx[np.linspace(0, len(idx) - 1, min(200, len(idx))).astype(int)]
            for i in sample:
                solver.solve(targets.targets2base[i], targets.q_starts[i])
            batch[f"{solver.name}_one_at_a_time_{label}_per_s"] = len(sample) / (time.perf_counter() - began)
    out["batch"] = batch
    out["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                      "cpus": os.cpu_count()}
    return out


def _p999(t: dict[str, float]) -> str:
    """A p99.9 cell (older result files have none)."""
    return f"{t['p99.9']:.0f}" if "p99.9" in t else "–"


def _share(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.2f} %"


def solvers_table(r: dict[str, Any]) -> str:
    dls = r["solvers"]["dls"]
    gn = r["solvers"].get("gn")  # the compiled numerical peer (older result files have none)
    passes = r.get("passes", 1)
    lines = [f"Solvers on {r['targets']} targets of the paper's protocol (seed {r['seed']}), one request at a time, "
             f"one process ({r['machine']['processor']}, {r['machine']['cpus']} cores); a target's time is the "
             f"fastest of {passes} passes over the list (the solver's own cost; the last column is one pass, "
             "the machine's interruptions included).", "",
             "| solver | half | time µs p50 / p99 / p99.9 / max | p50 / GN p50 | p50 / DLS p50 | p99 / p50 | "
             "p99 / p50, one pass | success 0.01 mm & 0.01° | success 0.1 mm & 0.1° | pos. error median mm | "
             "orient. error median ° | < 1e-4 mm & 1e-4° |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, per in r["solvers"].items():
        for half in ("reachable", "scaled"):
            s, t = per[half], per[half]["time_us"]
            one = s.get("time_us_single_pass", t)
            lines.append(
                f"| {name} | {half} | {t['p50']:.0f} / {t['p99']:.0f} / {_p999(t)} / {t['max']:.0f} | "
                + (f"{t['p50'] / gn[half]['time_us']['p50']:.2f} | " if gn else "– | ")
                + f"{t['p50'] / dls[half]['time_us']['p50']:.2f} | {t['p99'] / t['p50']:.2f} | "
                f"{one['p99'] / one['p50']:.2f} | {_share(s.get('success_0.01mm_0.01deg'))} | "
                f"{100 * s['success_0.1mm_0.1deg']:.2f} % | {s['position_error_mm_median']:.2g} | "
                f"{s['orientation_error_deg_median']:.2g} | {100 * s['below_1e-4']:.2f} % |")
    if "machine_jitter" in r:
        j = r["machine_jitter"]
        lines += ["", f"The machine's own jitter: one reachable target solved by the policy {j['n']} times (the same "
                  f"work each time): p50 {j['p50']:.0f} µs, p99 {j['p99']:.0f} µs, "
                  f"p99 / p50 = {j['p99'] / j['p50']:.2f}."]
    if "policy_step" in r:
        c = r["policy_step"]
        lines += ["", f"A policy step's cost: the onnxruntime call ({c['onnxruntime_path']}) "
                  f"{c['onnxruntime_us']:.1f} µs, the compiled step kernel {c['kernel_us']:.1f} µs (called from "
                  f"Python); that target's whole solve, {c['steps']} steps, {c['per_step_us']:.1f} µs a step "
                  "(with the start and the result)."]
    tele = r["teleoperation"]
    lines += ["", f"Teleoperation (a move of median {tele['move_mm_median']:.2f} mm and {tele['move_deg_median']:.2f}° "
              "from the current configuration, which is the start):", "",
              "| solver | time µs p50 / p99 / p99.9 / max | reached |", "|---|---|---|"]
    for name, s in tele["solvers"].items():
        t = s["time_us"]
        lines.append(f"| {name} | {t['p50']:.0f} / {t['p99']:.0f} / {_p999(t)} / {t['max']:.0f} | "
                     f"{100 * s['reached']:.1f} % |")
    idle = r.get("idle")
    if idle:  # older result files have none
        lines += ["", f"After an idle {idle['gap_ms']:.0f} ms (each of {idle['n']} reachable targets solved after a "
                  "sleep, as the service's worker waits for the next target: the caches, and on a VM the core, "
                  "cold):", "", "| solver | time µs p50 / p99 / max |", "|---|---|"]
        for name, s in idle["solvers"].items():
            t = s["time_us"]
            lines.append(f"| {name} | {t['p50']:.0f} / {t['p99']:.0f} / {t['max']:.0f} |")
    for goal, per_goal in r.get("goals", {}).items():
        lines += ["", f"Goal `{goal}` (`endo-ik eval --goal {goal}`'s targets, tolerance 0.01 mm):", "",
                  "| solver | time µs p50 / p99 / max | position within 0.01 mm |", "|---|---|---|"]
        for name, s in per_goal.items():
            if not s["served"]:
                lines.append(f"| {name} | not served: it solves {', '.join(s['goals'])} goals only | |")
                continue
            t = s["time_us"]
            lines.append(f"| {name} | {t['p50']:.0f} / {t['p99']:.0f} / {t['max']:.0f} | "
                         f"{100 * s['position_within']:.1f} % |")
    b = r["batch"]
    lines += ["", f"Throughput (solves per second, {b['n']:.0f} targets):", "", "| how | reachable | mixed halves |",
              "|---|---|---|",
              f"| policy, all at once (lockstep batch) | {b['policy_batched_reachable_per_s']:.0f} | "
              f"{b['policy_batched_mixed_per_s']:.0f} |"]
    for name in r["solvers"]:
        lines.append(f"| {name}, one at a time | {b[f'{name}_one_at_a_time_reachable_per_s']:.0f} | "
                     f"{b[f'{name}_one_at_a_time_mixed_per_s']:.0f} |")
    return "\n".join(lines) + "\n"


def solvers_plot(r: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(r["solvers"])
    fig, ax = plt.subplots(figsize=(8, 4))
    for k, half in enumerate(("reachable", "scaled")):
        p50 = [r["solvers"][n][half]["time_us"]["p50"] for n in names]
        p99 = [r["solvers"][n][half]["time_us"]["p99"] for n in names]
        x = np.arange(len(names)) + 0.4 * k
        ax.bar(x, p50, width=0.38, label=f"{half} p50")
        ax.scatter(x, p99, marker="_", s=300, color="black", label="p99" if k == 0 else None)
    ax.set_xticks(np.arange(len(names)) + 0.2, names)
    ax.set_yscale("log")
    ax.set_ylabel("solve time (µs)")
    ax.legend()
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
