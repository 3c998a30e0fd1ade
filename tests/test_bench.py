"""``endo-ik bench`` runs end to end on a small scale and its tables say what they measured (no timing asserted)."""

from __future__ import annotations

import pytest

from service.tools.bench import bench_service, bench_solvers, service_table, solvers_table


@pytest.mark.slow  # every solver over the protocol's targets (about 10 s)
def test_the_solver_bench_measures_every_solver_and_the_machines_jitter():
    r = bench_solvers(n=12, teleop_n=6, batch_n=6, passes=2)
    assert set(r["solvers"]) == {"policy", "policy+polish", "gn", "dls", "lsq"}
    for per in r["solvers"].values():
        for half in ("reachable", "scaled"):
            assert per[half]["time_us"]["n"] == 6 and per[half]["time_us_single_pass"]["n"] == 6
            assert per[half]["limit_violations"] == 0
    assert r["solvers"]["policy"]["reachable"]["success_0.1mm_0.1deg"] == 1.0
    assert r["solvers"]["gn"]["reachable"]["success_0.1mm_0.1deg"] == 1.0
    assert r["machine_jitter"]["n"] == 1000
    step = r["policy_step"]  # a policy step in parts: the onnxruntime call and the kernel are each a share of it
    assert 0 < step["onnxruntime_us"] < step["per_step_us"] and 0 < step["kernel_us"] < step["per_step_us"]
    table = solvers_table(r)
    assert "A policy step's cost: the onnxruntime call" in table and "p50 / p99 / p99.9 / max" in table
    assert "fastest of 2 passes" in table and "| policy | reachable |" in table and "The machine's own jitter" in table
    assert "p50 / GN p50" in table and "| gn | reachable |" in table
    for goal in ("position", "position_priority"):  # each goal kind beside its numerical peer
        for name in ("gn", "policy"):
            assert r["goals"][goal][name]["served"] and r["goals"][goal][name]["position_within"] == 1.0
    assert "Goal `position_priority`" in table
    idle = r["idle"]  # the fast solvers after an idle millisecond each, on the reachable half's targets
    assert idle["n"] == 6 and set(idle["solvers"]) == {"policy", "gn"}
    assert all(s["time_us"]["n"] == 6 for s in idle["solvers"].values())
    assert "After an idle 1 ms" in table and "| gn |" in table.split("After an idle")[1]


def test_the_service_bench_compares_target_to_result_with_the_bare_round_trip():
    r = bench_service(n=10)
    for case in ("teleoperation", "random"):
        assert r[f"{case}_target_to_result_us"]["n"] == 10
        assert r[f"{case}_reached"] == 1.0
        # a result cannot arrive before the solve that produced it is done
        assert r[f"{case}_target_to_result_us"]["p50"] > r[f"{case}_solve_us"]["p50"]
    assert "bare round trips" in service_table(r)


def test_the_stream_bench_puts_targets_at_a_rate_beside_the_bare_echo_and_every_one_is_recorded(tmp_path):
    from service.tools.bench import bench_stream, stream_table

    r = bench_stream(rate_hz=200.0, seconds=2.0, recordings=tmp_path / "recordings")
    echo, service = r["echo"], r["service"]
    assert echo["sent"] == service["sent"] == 400 and echo["answered"] == 400
    # each target is answered or conflated (counted by the service), never lost between the two
    assert service["answered"] + service["dropped_by_service"] == 400
    assert service["requests_recorded"] == 400
    for side in (echo, service):
        assert 0 < side["p50"] <= side["p99"] <= side["p99.9"] <= side["max"]
        assert side["cpu_us_per_target"] > 0 and side["cpu_us_per_target_zenoh"] > 0
    # the service's own threads are told apart by the names it gives them (the echo gives none)
    assert 0 < service["cpu_us_per_target_targets"] <= service["cpu_us_per_target_service"]
    assert echo["cpu_us_per_target_targets"] == echo["cpu_us_per_target_recorder"] == 0
    # the echo that conflates as the service does answers or drops each target
    conflating = r["echo_conflating"]
    assert conflating["sent"] == 400 and 0 < conflating["answered"] <= 400
    table = stream_table(r)
    assert "bare Python Zenoh echo" in table and "endo-ik serve, target → IKResult" in table
    assert "the echo, conflating" in table and f"no work per target: {conflating['unanswered']} of 400" in table
    assert "requests recorded 400 of 400" in table


def test_the_conflating_echo_answers_the_newest_of_a_burst_and_nothing_twice():
    from pathlib import Path

    import zenoh

    from service.core.kinematics import Instrument
    from service.edge import thread_names
    from service.edge.zenoh_config import client_config
    from service.tools import spawn, stream

    inst = Instrument.default()
    payloads = stream.target_payloads(inst, stream.smooth_path(inst, 300, 1000.0))
    echo = stream.start_echo(spawn.free_port(), conflate=True)
    try:
        with zenoh.open(client_config(echo.endpoint)) as session:  # 300 puts back to back: a burst
            run = stream.stream(session, stream.ECHO_IN, stream.ECHO_OUT, payloads, 1e7, pid=echo.proc.pid)
        names = {(task / "comm").read_text().strip() for task in Path(f"/proc/{echo.proc.pid}/task").iterdir()}
    finally:
        echo.stop()
    assert run.received_ns[-1] > 0  # the newest is always answered
    assert 0 < run.answered <= 300  # each at most once (an id answered twice is counted once by the client)
    assert thread_names.TARGETS in names  # one worker, named as the service's (its CPU is told apart by the name)
