"""Deadlines: a request's time budget as policy steps; a cut best effort answers ``timed_out``, a reached one meets
it, the cut is recorded and replay cuts the same solve at the same step."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from service.core.kinematics import Instrument
from service.edge.config import InstrumentSettings
from service.edge.handler import InstrumentState, RequestHandler, step_budget
from service.edge.wire import MSGPACK, WireError, decode_target, pack, pose_fields
from service.solvers.policy import PolicySolver
from tests.zenoh_helpers import client, query, start_service, stop_service

INST = Instrument.default()
Q_GOAL = np.array([12.0, 0.3, -0.2, 0.4, 0.1])
Q_FAR = np.array([24.0, 1.05, 1.05, -1.05, 1.0])  # 20 % past the limits: unreachable, the loop runs long


def target(rid: str, q, **extra) -> bytes:
    return pack({"id": rid, **pose_fields(INST.fk(np.asarray(q, dtype=float))), **extra})


def home(settings: InstrumentSettings) -> InstrumentState:
    return InstrumentState.home(settings.resolved(INST))


def start_of(outcome) -> dict:
    return next(msgpack.unpackb(r.data) for r in outcome.records if r.kind == "start")


def test_a_step_budget_cuts_a_best_effort_to_timed_out_with_its_best_so_far(shipped_solver):
    T, q0 = INST.fk(Q_FAR), np.zeros(5)
    whole = shipped_solver.solve(T, q0)
    assert whole.status == "unreachable" and whole.steps > 8
    cut = shipped_solver.solve(T, q0, max_steps=5)
    assert cut.status == "timed_out" and cut.steps == 5
    assert INST.within_limits(cut.q) and np.all(INST.within_limits(cut.path))
    assert cut.position_error_mm >= whole.position_error_mm  # the best of five steps, not finished
    again = shipped_solver.solve(T, q0, max_steps=5)  # steps, not time: the same cut every time
    assert again.q.tobytes() == cut.q.tobytes() and again.steps == cut.steps


def test_a_reached_answer_within_its_budget_is_the_answer_without_one(shipped_solver):
    T, q0 = INST.fk(Q_GOAL), INST.clamp(Q_GOAL + 0.02)
    free = shipped_solver.solve(T, q0)
    assert free.status == "reached"
    met = shipped_solver.solve(T, q0, max_steps=free.steps + 10)
    assert met.status == "reached" and met.q.tobytes() == free.q.tobytes() and met.steps == free.steps


def test_the_step_cost_is_measured_once_and_turns_a_deadline_into_steps(shipped_solver):
    cost = shipped_solver.step_cost_us()
    assert 0.1 < cost < 10_000 and shipped_solver.step_cost_us() == cost
    assert step_budget(10.5 * cost, cost) == 10 and step_budget(0.5 * cost, cost) == 1


def test_a_deadline_request_answers_timed_out_and_moves_only_if_approximation_is_allowed(shipped_solver,
                                                                                        table_workspace):
    settings = InstrumentSettings("left")
    handler = RequestHandler(shipped_solver, settings, table_workspace)
    deadline = 3.5 * shipped_solver.step_cost_us()
    out = handler.answer(target("d-1", Q_FAR, deadline_us=deadline), "solve", "k", 0, home(settings))
    result = out.result.body
    assert result["status"] == "timed_out" and not result["commanded"] and not out.commands
    assert result["steps"] == 3 and result["limited_by"] in ("position", "orientation")
    assert "deadline" in result["message"]
    start = start_of(out)
    assert start["deadline_us"] == deadline and start["max_steps"] == 3
    moved = handler.answer(target("d-2", Q_FAR, deadline_us=deadline, allow_approximate=True), "solve", "k", 0,
                           home(settings))
    assert moved.result.body["status"] == "timed_out" and moved.result.body["commanded"] and moved.commands
    assert all(INST.within_limits(np.array(c.body["q"])) for c in moved.commands)
    assert handler.answer(target("d-3", Q_GOAL), "solve", "k", 0, home(settings)).count.verdict != "timed_out"


def test_the_instruments_deadline_applies_to_a_request_that_names_none(shipped_solver, table_workspace):
    settings = InstrumentSettings("left", deadline_us=2.5 * shipped_solver.step_cost_us())
    handler = RequestHandler(shipped_solver, settings, table_workspace)
    out = handler.answer(target("s-1", Q_FAR), "solve", "k", 0, home(settings))
    assert out.result.body["status"] == "timed_out" and start_of(out)["max_steps"] == 2
    own = handler.answer(target("s-2", Q_FAR, deadline_us=1e6), "solve", "k", 0, home(settings))  # its own wins
    assert own.result.body["status"] == "unreachable" and start_of(own)["deadline_us"] == 1e6


@pytest.mark.parametrize("bad", [0, -5, 2e6, "soon", True, None])
def test_a_deadline_outside_the_schema_is_refused_by_name(table_workspace, bad):
    with pytest.raises(WireError) as err:
        decode_target(target("b", Q_GOAL, deadline_us=bad), INST, table_workspace, MSGPACK)
    assert err.value.field in ("deadline_us", "payload")


def test_a_recorded_deadline_replays_at_the_same_cut_and_checks_clean(tmp_path, capsys):
    from service.cli import main

    svc = start_service(tmp_path)
    try:
        with client(svc.port) as (session, _, _):
            ok, cut = query(session, "endo/ik/left/solve", target("r-1", Q_FAR, deadline_us=40.0,
                                                                   allow_approximate=True))
            assert ok and cut["status"] == "timed_out" and cut["commanded"]
            ok, met = query(session, "endo/ik/left/solve", target("r-2", [*cut["q"][:1], 0.1, 0.1, 0.1, 0.1],
                                                                   deadline_us=1e5))
            assert ok and met["status"] == "reached"
        far = pose_fields(INST.fk(Q_FAR))["position"]
        code = main(["client", "--connect", f"tcp/127.0.0.1:{svc.port}", "--query", "--position", *map(str, far),
                     "--deadline-us", "20", "--timeout", "10"])
        said = capsys.readouterr().out
        assert code == 0 and '"status": "timed_out"' in said and '"commanded": false' in said, said
    finally:
        stop_service(svc)
    assert main(["replay", str(svc.recordings), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "0 changed" in out and "OK" in out
    assert main(["replay", "--check", str(svc.recordings), "--no-progress"]) == 0


def test_the_restarts_share_the_budget_and_run_whole_without_one(shipped_solver):
    restarted = PolicySolver.load(restarts=3)
    T, q0 = INST.fk(Q_FAR), np.zeros(5)
    first = shipped_solver.solve(T, q0)  # the same model without restarts: the first attempt alone
    free = restarted.solve(T, q0)
    assert free.status == "unreachable" and free.steps > first.steps  # the restarts ran, each its whole loop
    budget = first.steps + 3
    cut = restarted.solve(T, q0, max_steps=budget)
    assert cut.status == "timed_out" and cut.steps == budget and INST.within_limits(cut.q)
    roomy = restarted.solve(T, q0, max_steps=free.steps + 1)  # more than it takes: the answer without a deadline
    assert roomy.status == "unreachable" and roomy.q.tobytes() == free.q.tobytes()


@pytest.mark.parametrize("bad", [0, -1.0, 2e6, float("nan"), True])
def test_the_instruments_deadline_setting_is_checked(bad):
    from service.edge.config import SettingsError

    with pytest.raises(SettingsError, match="deadline_us"):
        InstrumentSettings("left", deadline_us=bad)
