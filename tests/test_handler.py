"""The request handler in-process: the shipped policy, real targets, a fake clock; no Zenoh, no sleeps."""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest

from service.core.goals import Goal
from service.core.kinematics import Array, Instrument
from service.edge.config import InstrumentSettings
from service.edge.counters import Count, Counters, Tally
from service.edge.handler import (
    Clock,
    InstrumentState,
    Outcome,
    RequestHandler,
    commanded_steps,
    conflate,
    merged_tolerance,
)
from service.edge.messages import status_reply
from service.edge.recording_state import RecordingState
from service.edge.wire import (
    RequestedTolerance,
    TargetRequest,
    WireError,
    Workspace,
    check_schema,
    decode_target,
    pack,
    pose_fields,
)
from service.solvers.policy import PolicySolver
from service.solvers.result import SolveResult, Tolerance, pose_errors
from tests.wire_examples import BAD, valid

INST = Instrument.default()
SETTINGS = InstrumentSettings("left").resolved(INST)  # the handler's own: Table I's home and speed bounds
TARGET_KEY, SOLVE_KEY = "endo/ik/left/target", "endo/ik/left/solve"
RECORD_SCHEMAS = {"start": "record_start", "joints": "joint_command", "result": "ik_result",
                  "rejected": "record_rejected", "dropped": "record_dropped"}
Q_GOAL = np.array([12.0, 0.3, -0.2, 0.4, 0.1])
Q_FAR = np.array([24.0, 1.05, 1.05, -1.05, 1.0])  # 20 % past the limits: unreachable


def fake_clock() -> Clock:
    """Wall time 1, 2, 3 … ns; each solve takes 250 µs exactly."""
    wall, perf = itertools.count(1), itertools.count(0, 250_000)
    return Clock(wall_ns=lambda: next(wall), perf_ns=lambda: next(perf))


@pytest.fixture(scope="module")
def solver(shipped_solver) -> PolicySolver:
    return shipped_solver


@pytest.fixture(scope="module")
def workspace(table_workspace) -> Workspace:
    return table_workspace


@pytest.fixture
def handler(solver, workspace) -> RequestHandler:
    return RequestHandler(solver, SETTINGS, workspace, fake_clock())


def request(rid: str | int, q_goal: Array, seed: Array | None = None, tolerance: RequestedTolerance | None = None,
            allow_approximate: bool = False) -> TargetRequest:
    return TargetRequest(rid, INST.fk(np.asarray(q_goal, dtype=float)), None if seed is None else np.asarray(seed),
                         tolerance, allow_approximate, None)


def target_msg(rid: str, q: Array, **extra: object) -> dict:
    """A TargetPose map for the tip pose of ``q``, as a client sends it."""
    return {"id": rid, **pose_fields(INST.fk(np.asarray(q, dtype=float))), **extra}


def home() -> InstrumentState:
    return InstrumentState.home(SETTINGS)


def body(outcome: Outcome) -> dict:
    assert outcome.result is not None
    return dict(outcome.result.body)


def records(outcome: Outcome) -> list[tuple[str, dict]]:
    """``(kind, decoded body)`` of every record, each checked against its schema."""
    out = []
    for r in outcome.records:
        decoded = msgpack.unpackb(r.data)
        check_schema(RECORD_SCHEMAS[r.kind], decoded)
        out.append((r.kind, decoded))
    return out


def start_record(outcome: Outcome) -> dict:
    return next(b for kind, b in records(outcome) if kind == "start")


def commands(outcome: Outcome) -> list[dict]:
    return [dict(c.body) for c in outcome.commands]


# -- the start state ---------------------------------------------------------------------------------


def test_a_seed_is_the_start_whatever_else_is_known(handler):
    state = home().with_measured(np.array([3.0, 0, 0, 0, 0])).with_command(np.array([9.0, 0, 0, 0, 0]))
    seed = np.array([5.0, 0.1, 0.1, 0.1, 0.1])
    out = handler.handle(request("s-1", Q_GOAL, seed=seed), "solve", 7, state)
    assert body(out)["start_source"] == "seed" and body(out)["q_start"] == seed.tolist()
    model = handler.solver.tolerance
    assert start_record(out) == {
        "id": "s-1", "q_start": seed.tolist(), "start_source": "seed",
        "tolerance": {"position_mm": model.position_mm, "orientation_deg": model.orientation_deg},
        "allow_approximate": False, "source": "solve", "received_ns": 7, "prefer": "nearest"}


def test_without_a_seed_the_measured_joint_state_beats_the_last_command(handler):
    state = home().with_command(np.array([9.0, 0, 0, 0, 0])).with_measured(np.array([3.0, 0, 0, 0, 0]))
    out = handler.handle(request("s-2", Q_GOAL), "target", 1, state)
    assert body(out)["start_source"] == "joint_state" and body(out)["q_start"] == [3.0, 0.0, 0.0, 0.0, 0.0]
    assert start_record(out)["start_source"] == "joint_state" and start_record(out)["source"] == "target"


def test_without_seed_or_joint_state_the_last_command_is_the_start(handler):
    state = home().with_command(np.array([9.0, 0.1, 0, 0, 0]))
    out = handler.handle(request("s-3", Q_GOAL), "solve", 1, state)
    assert body(out)["start_source"] == "last_command" and body(out)["q_start"] == [9.0, 0.1, 0.0, 0.0, 0.0]


def test_at_start_the_last_command_is_home_and_a_commanded_solve_becomes_the_next_start(handler):
    state = home()
    first = handler.handle(request("h-1", Q_GOAL), "solve", 1, state)
    assert body(first)["start_source"] == "last_command" and body(first)["q_start"] == list(SETTINGS.home_q)
    assert first.commanded_q is not None
    np.testing.assert_array_equal(first.commanded_q, body(first)["q"])
    again = handler.handle(request("h-2", Q_GOAL), "solve", 2, state.with_command(first.commanded_q))
    assert body(again)["start_source"] == "last_command" and body(again)["q_start"] == body(first)["q"]


# -- the tolerance -----------------------------------------------------------------------------------


def test_a_bound_the_request_leaves_out_stays_the_models():
    model = Tolerance(0.01, 0.02)
    assert merged_tolerance(model, None) == model
    assert merged_tolerance(model, RequestedTolerance(None, None)) == model
    assert merged_tolerance(model, RequestedTolerance(0.5, None)) == Tolerance(0.5, 0.02)
    assert merged_tolerance(model, RequestedTolerance(None, 0.3)) == Tolerance(0.01, 0.3)
    assert merged_tolerance(model, RequestedTolerance(0.5, 0.3)) == Tolerance(0.5, 0.3)


def test_a_requested_tolerance_is_the_reach_test_and_a_missing_bound_stays_the_models(handler, workspace):
    """From the bytes, as the service receives them (the in-process form of the service test it replaces)."""
    model = handler.solver.tolerance
    q_goal = np.array([9.0, 0.1, -0.2, 0.3, 0.1])
    one = handler.answer(pack(target_msg("tol-1", q_goal, tolerance={"position_mm": 0.5})), "solve", SOLVE_KEY, 1,
                         home())
    r = body(one)
    assert r["status"] == "reached" and r["position_error_mm"] <= 0.5
    assert r["orientation_error_deg"] <= model.orientation_deg  # the model's orientation bound
    assert start_record(one)["tolerance"] == {"position_mm": 0.5, "orientation_deg": model.orientation_deg}
    assert one.commanded_q is not None
    both = handler.answer(pack(target_msg("tol-2", q_goal + 0.05, tolerance={"position_mm": 0.0001,
                                                                              "orientation_deg": 0.0001})),
                          "solve", SOLVE_KEY, 2, home().with_command(one.commanded_q))
    tight = body(both)
    assert tight["status"] == "reached"
    assert tight["position_error_mm"] <= 0.0001 and tight["orientation_error_deg"] <= 0.0001
    assert start_record(both)["tolerance"] == {"position_mm": 0.0001, "orientation_deg": 0.0001}
    none = handler.answer(pack(target_msg("tol-3", q_goal)), "solve", SOLVE_KEY, 3, home())
    assert start_record(none)["tolerance"] == {"position_mm": model.position_mm,
                                               "orientation_deg": model.orientation_deg}
    assert body(none)["position_error_mm"] <= model.position_mm


# -- verdicts and what is commanded ------------------------------------------------------------------


def test_a_reached_target_is_commanded_and_says_in_how_many_steps(handler):
    out = handler.handle(request("r-1", Q_GOAL), "target", 1, home())
    r = body(out)
    steps = f"{r['steps']} step{'' if r['steps'] == 1 else 's'}"
    assert r["status"] == "reached" and r["commanded"] and r["message"] == f"reached in {steps}"
    assert out.ok and out.count == Count(requests=1, verdict="reached", commands=len(out.commands), solve_us=250.0)
    assert r["solve_time_us"] == 250.0 and r["model"] == handler.solver.model_id and r["instrument"] == "left"
    assert commands(out)[-1]["q"] == r["q"] and commands(out)[-1]["final"]


def test_an_unreachable_target_is_not_commanded_without_allow_approximate(handler):
    out = handler.handle(request("u-1", Q_FAR), "solve", 1, home())
    r = body(out)
    assert r["status"] == "unreachable" and not r["commanded"] and INST.within_limits(np.array(r["q"]))
    assert r["message"] == (f"best effort after {r['steps']} steps: {r['position_error_mm']:.3g} mm, "
                            f"{r['orientation_error_deg']:.3g}° from the target; not commanded")
    assert out.commands == () and out.commanded_q is None and out.sent == [] and out.alarm is None
    assert [kind for kind, _ in records(out)] == ["start", "result"]
    assert out.count == Count(requests=1, verdict="unreachable", commands=0, solve_us=250.0)


def test_an_unreachable_target_is_commanded_with_allow_approximate(handler):
    out = handler.handle(request("u-2", Q_FAR, allow_approximate=True), "solve", 1, home())
    r = body(out)
    assert r["status"] == "unreachable" and r["commanded"]
    assert r["message"].endswith("from the target; commanded (allow_approximate)")
    assert commands(out)[-1]["final"] and commands(out)[-1]["q"] == r["q"]
    assert out.commanded_q is not None and start_record(out)["allow_approximate"] is True


def test_a_failed_solve_moves_nothing(handler):
    # A start no solve can use (non-finite: the decoder lets none in, so only a broken state could hold one);
    # the shipped solver's own guard then answers failed, and even allow_approximate moves nothing.
    broken = home().with_command(np.array([np.nan, 0.0, 0.0, 0.0, 0.0]))
    out = handler.handle(request("f-1", Q_GOAL, allow_approximate=True), "solve", 1, broken)
    r = body(out)
    assert r["status"] == "failed" and not r["commanded"]
    assert r["message"] == "no usable solution; the instrument does not move"
    assert out.commands == () and out.commanded_q is None and out.sent == [] and out.alarm is None
    assert out.count == Count(requests=1, verdict="failed", commands=0, solve_us=250.0)
    assert [kind for kind, _ in records(out)] == ["start", "result"]


# -- the near rule -----------------------------------------------------------------------------------


def test_a_target_far_from_the_tip_is_commanded_step_by_step_then_final(handler):
    out = handler.handle(request("n-1", Q_GOAL), "target", 1, home())
    sent = commands(out)
    assert body(out)["status"] == "reached" and len(sent) > 1
    # every point of the commanded path after the start, in order (a policy step larger than a command is its
    # interpolated points), and it ends where it reached
    assert [c["step"] for c in sent] == list(range(1, len(sent) + 1)) and len(sent) >= body(out)["steps"]
    assert sent[-1]["q"] == body(out)["q"]
    assert [c["final"] for c in sent] == [False] * (len(sent) - 1) + [True]
    for c in sent:
        check_schema("joint_command", c)
        assert c["id"] == "n-1" and INST.within_limits(np.array(c["q"]))
    steps = np.array([c["q"] for c in sent])
    assert np.all(np.abs(np.diff(steps, axis=0)) <= np.array([1.0, 0.05, 0.05, 0.05, 0.05]) + 1e-9)
    assert [(k, q.tolist(), stamp) for k, q, stamp in out.sent] == [(c["step"], c["q"], c["stamp_ns"]) for c in sent]
    stamps = [c["stamp_ns"] for c in sent]
    assert stamps == sorted(stamps) and body(out)["stamp_ns"] > stamps[-1]  # stamped in the order they are sent
    assert [kind for kind, _ in records(out)] == ["start", *["joints"] * len(sent), "result"]
    assert [r.data for r in out.records[1:-1]] == [c.data for c in out.commands]  # the bytes published


def test_a_target_near_the_tip_is_commanded_as_its_final_q_only(handler):
    first = handler.handle(request("n-2", Q_GOAL), "target", 1, home())
    assert first.commanded_q is not None
    at_tip = home().with_command(first.commanded_q)
    nudge = first.commanded_q + np.array([0.3, 0.002, 0.002, 0.0, 0.0])  # well within 1 mm and 1°
    out = handler.handle(request("n-3", nudge), "target", 2, at_tip)
    r = body(out)
    assert r["commanded"] and len(out.commands) == 1
    (only,) = commands(out)
    assert only["final"] and only["q"] == r["q"] and INST.within_limits(np.array(only["q"]))
    assert r["status"] == "reached" and only["step"] == r["steps"] >= 1  # the final path index


def test_the_near_rule_reads_the_start_errors_the_solver_measured(solver, workspace):
    q_start = np.array([10.0, 0.1, 0.1, 0.1, 0.1])
    target = request("n-4", q_start + np.array([0.5, 0.0, 0.0, 0.0, 0.0]))
    r = solver.solve(target.target2base, q_start)
    assert 0.0 < r.start_position_error_mm < 1.0
    wide = RequestHandler(solver, InstrumentSettings("left", near_position_mm=1.0, near_orientation_deg=1.0),
                          workspace, fake_clock())
    narrow = RequestHandler(solver, InstrumentSettings("left", near_position_mm=r.start_position_error_mm / 2),
                            workspace, fake_clock())
    # the solver's start errors are the tip's errors at the start, by the numpy definition
    expected = pose_errors(INST, q_start, target.target2base)
    assert (r.start_position_error_mm, r.start_orientation_error_deg) == pytest.approx(expected, abs=1e-9)
    state = home().with_command(q_start)
    assert [c["step"] for c in commands(wide.handle(target, "target", 1, state))] == [len(r.path) - 1]
    assert [c["step"] for c in commands(narrow.handle(target, "target", 1, state))] == list(range(1, len(r.path)))


def test_commanded_steps_are_one_to_the_last_or_the_last_alone():
    assert list(commanded_steps(5, near=False)) == [1, 2, 3, 4]
    assert list(commanded_steps(5, near=True)) == [4]
    assert list(commanded_steps(1, near=False)) == [0]  # a path of the start alone: the start is the final q


# -- the last line of defence ------------------------------------------------------------------------


@dataclass
class CraftedSolver:
    """Returns one crafted result, whatever is asked (for the cases a real solver must never produce)."""

    result: SolveResult
    name: str = "crafted"
    model_id: str = "crafted-model"
    instrument: Instrument = INST
    tolerance: Tolerance = field(default_factory=Tolerance)
    goals: tuple[Goal, ...] = ("pose",)

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose", max_steps: int | None = None, prefer: str | None = None) -> SolveResult:
        return self.result

    def model_for(self, goal: Goal) -> str:
        return self.model_id

    def step_cost_us(self, goal: Goal = "pose") -> float:
        return 1.0


def crafted(path: Array) -> SolveResult:
    return SolveResult(status="reached", q=path[-1].copy(), path=path, steps=len(path) - 1, position_error_mm=0.0,
                       orientation_error_deg=0.0, solver="crafted", start_position_error_mm=10.0,
                       start_orientation_error_deg=10.0)


@pytest.mark.parametrize("bad", [np.array([0.0, 1.5, 0.0, 0.0, 0.0]), np.array([0.0, np.nan, 0.0, 0.0, 0.0]),
                                 np.array([np.inf, 0.0, 0.0, 0.0, 0.0])], ids=["outside", "nan", "inf"])
def test_a_path_with_a_point_outside_the_limits_or_not_finite_is_never_commanded(workspace, bad):
    path = np.array([[0.0] * 5, bad, [1.0, 0.0, 0.0, 0.0, 0.0]])
    h = RequestHandler(CraftedSolver(crafted(path)), SETTINGS, workspace, fake_clock())
    out = h.handle(request("d-1", Q_GOAL), "target", 1, home())
    r = body(out)
    assert r["status"] == "reached" and not r["commanded"]  # the verdict stands; nothing moves
    assert out.commands == () and out.commanded_q is None and out.sent == []
    assert out.alarm is not None and "outside the limits" in out.alarm
    assert [kind for kind, _ in records(out)] == ["start", "result"] and out.count.commands == 0
    # the same path inside the limits is commanded: the defence refused the bad point, not the result
    fine = RequestHandler(CraftedSolver(crafted(np.array([[0.0] * 5, [0.5, 0, 0, 0, 0], [1.0, 0, 0, 0, 0]]))),
                          SETTINGS, workspace, fake_clock()).handle(request("d-2", Q_GOAL), "target", 1, home())
    assert [c["step"] for c in commands(fine)] == [1, 2] and fine.alarm is None


# -- rejections ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(("case", "payload", "field", "fragment"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_payload_is_rejected_by_name_and_recorded(handler, case, payload, field, fragment):
    out = handler.answer(payload, "solve", SOLVE_KEY, 1, home())
    r = body(out)
    check_schema("ik_result", r)
    assert r["status"] == "rejected" and r["q"] is None and not r["commanded"] and not out.ok
    assert r["message"].startswith(field) and fragment in r["message"]
    assert r["solver"] == handler.solver.name and r["model"] == handler.solver.model_id and r["instrument"] == "left"
    assert out.commands == () and out.commanded_q is None
    assert out.count == Count(requests=1, rejected=1)
    (kind, rejected), (kind2, result) = records(out)
    assert (kind, kind2) == ("rejected", "result") and result == r and out.records[1].data == out.result.data
    assert rejected["key"] == SOLVE_KEY and rejected["payload"] is None and rejected["id"] == r["id"]
    assert rejected["field"].startswith(field) and rejected["message"] == r["message"]
    assert rejected["message"] == f"{rejected['field']}: {rejected['problem']}"


def test_a_rejection_echoes_a_usable_id_and_the_decoders_exact_text(handler, workspace):
    payload = pack(valid(id="bad-put", orientation=[0.0, 0.0, 2.0, 0.0]))
    with pytest.raises(WireError) as err:
        decode_target(payload, INST, workspace)
    out = handler.answer(payload, "target", TARGET_KEY, 1, home())
    assert body(out)["id"] == "bad-put" and body(out)["message"] == str(err.value)
    assert "norm 2" in body(out)["message"] and records(out)[0][1]["key"] == TARGET_KEY


def test_a_busy_query_is_refused_recorded_and_not_counted_as_a_request(handler):
    out = handler.busy(SOLVE_KEY, "busy: 64 queries already waiting on left")
    assert body(out)["status"] == "rejected" and body(out)["message"] == "busy: 64 queries already waiting on left"
    (kind, rec), = records(out)
    assert kind == "rejected" and rec["field"] == "payload" and rec["message"].startswith("payload: busy")
    assert out.count == Count(rejected=1)


def test_a_refused_joint_state_is_recorded_with_its_bytes_and_answered_to_nobody(handler):
    payload = msgpack.packb({"q": [99.0, 0, 0, 0, 0]})
    err = WireError("q", "[99.0, 0.0, 0.0, 0.0, 0.0] outside the joint limits")
    out = handler.refuse_joint_state(payload, err, "endo/ik/left/joint_state")
    assert out.result is None and not out.ok and out.count == Count(rejected=1)
    (kind, rec), = records(out)
    assert kind == "rejected" and rec["payload"] == payload.hex() and rec["key"] == "endo/ik/left/joint_state"


# -- joint states: no faster than the instrument moves -----------------------------------------------

JOINT_STATE_KEY = "endo/ik/left/joint_state"
MS = 1_000_000  # ns


@dataclass
class ManualClock:
    """A clock the test sets: wall and monotonic time are both ``now_ns``."""

    now_ns: int = 0

    def clock(self) -> Clock:
        return Clock(wall_ns=lambda: self.now_ns, perf_ns=lambda: self.now_ns)


@pytest.fixture
def timed(solver, workspace) -> tuple[RequestHandler, ManualClock]:
    """A handler on a clock the test moves, with the default bound (50 mm/s, 6 rad/s, 20 ms margin)."""
    manual = ManualClock()
    return RequestHandler(solver, SETTINGS, workspace, manual.clock()), manual


def test_the_default_speed_bound_is_per_joint_mm_then_rad_per_second():
    assert SETTINGS.max_joint_speed == (50.0, 6.0, 6.0, 6.0, 6.0) and SETTINGS.joint_state_margin_s == 0.02


def test_a_joint_state_the_instrument_can_reach_in_the_time_since_the_last_is_the_next_start(timed):
    handler, manual = timed
    state = InstrumentState.home(SETTINGS, started_ns=0)
    manual.now_ns = 500 * MS  # 0.52 s with the margin: 26 mm and 3.12 rad
    q = np.array([12.0, 0.5, -0.5, 0.3, 0.1])
    state = handler.accept_joint_state(q, state)
    assert state.measured is not None and state.measured.tolist() == q.tolist() and state.measured_ns == 500 * MS
    manual.now_ns += 10 * MS  # 30 ms: 1.5 mm and 0.18 rad
    q2 = q + np.array([1.4, 0.17, -0.17, 0.17, -0.17])
    state = handler.accept_joint_state(q2, state)
    out = handler.handle(request("js-1", Q_GOAL), "target", 1, state)
    assert body(out)["start_source"] == "joint_state" and body(out)["q_start"] == q2.tolist()


@pytest.mark.parametrize(("jump", "field"), [
    ([1.6, 0, 0, 0, 0], "q[0]"),  # 1.6 mm in 10 ms (+20 ms margin): at most 1.5 mm
    ([0, 0, -0.19, 0, 0], "q[2]"),  # 0.19 rad: at most 0.18 rad
    ([0, 0, 0, 0, float("inf")], "q[4]"),  # not a number the bound can pass (decode refuses it before, too)
])
def test_a_joint_state_that_jumps_farther_than_the_instrument_moves_is_refused_recorded_and_not_the_start(
        timed, jump, field):
    handler, manual = timed
    manual.now_ns = 1000 * MS
    q = np.array([10.0, 0.1, 0.2, 0.3, 0.4])
    state = handler.accept_joint_state(q, InstrumentState.home(SETTINGS))
    manual.now_ns += 10 * MS
    with pytest.raises(WireError) as err:
        handler.accept_joint_state(q + np.array(jump), state)
    assert err.value.field == field and "not used as a start" in err.value.problem
    unit = "mm" if field == "q[0]" else "rad"
    assert f"in 10 ms; the joint moves at most {0.03 * SETTINGS.max_joint_speed[int(field[2])]:.4g} {unit}" in str(
        err.value)
    payload = msgpack.packb({"q": (q + np.array(jump)).tolist()})
    out = handler.refuse_joint_state(payload, err.value, JOINT_STATE_KEY)
    assert out.result is None and out.count == Count(rejected=1)
    (kind, rec), = records(out)
    assert kind == "rejected" and rec["field"] == field and rec["message"] == str(err.value)
    assert rec["payload"] == payload.hex() and rec["key"] == JOINT_STATE_KEY
    # the state the node keeps is the one before: the next solve starts from the accepted joint state
    solved = handler.handle(request("js-2", Q_GOAL), "target", 1, state)
    assert body(solved)["start_source"] == "joint_state" and body(solved)["q_start"] == q.tolist()


def test_the_first_joint_state_is_bounded_from_the_last_command_over_the_time_since_the_start(timed):
    handler, manual = timed
    state = InstrumentState.home(SETTINGS, started_ns=100 * MS)
    manual.now_ns = 110 * MS  # 10 ms after the start: 1.5 mm from home at most
    far = np.array([10.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(WireError) as err:
        handler.accept_joint_state(far, state)
    assert err.value.field == "q[0]" and "from the last commanded q, since the start" in err.value.problem
    moved = state.with_command(np.array([9.0, 0.0, 0.0, 0.0, 0.0]))  # commanded since: the robot is on its way
    assert handler.accept_joint_state(far, moved).measured is not None
    manual.now_ns = 300 * MS  # 0.22 s with the margin: 11 mm
    assert handler.accept_joint_state(far, state).measured_ns == 300 * MS


def test_the_bound_counts_from_the_last_accepted_joint_state_not_from_a_refused_one(timed):
    handler, manual = timed
    manual.now_ns = 1000 * MS
    q = np.array([5.0, 0.0, 0.0, 0.0, 0.0])
    state = handler.accept_joint_state(q, InstrumentState.home(SETTINGS))
    for _ in range(4):  # a forger's jump, repeated every 10 ms: refused while the robot could not be there
        manual.now_ns += 10 * MS
        with pytest.raises(WireError):
            handler.accept_joint_state(np.array([20.0, 0.0, 0.0, 0.0, 0.0]), state)
    manual.now_ns += 10 * MS  # the robot's own report, 50 ms after its last: 0.5 mm on
    state = handler.accept_joint_state(q + np.array([0.5, 0.0, 0.0, 0.0, 0.0]), state)
    assert state.measured_ns == 1050 * MS and state.measured is not None and state.measured[0] == 5.5


def test_the_speed_bound_is_a_setting_of_the_instrument_read_from_the_settings_file(tmp_path):
    from service.edge.config import ServiceConfig, SettingsError

    path = tmp_path / "settings.json"
    path.write_text(json.dumps({"instruments": [
        {"name": "left", "max_joint_speed": [10, 1.5, 1.5, 1.5, 2.0], "joint_state_margin_s": 0.0}]}))
    (left,) = ServiceConfig.from_file(path).instruments
    assert left.max_joint_speed == (10.0, 1.5, 1.5, 1.5, 2.0) and left.joint_state_margin_s == 0.0
    assert ServiceConfig.from_dict(ServiceConfig(instruments=(left,)).to_dict()).instruments == (left,)
    for bad, fragment in (({"max_joint_speed": [10, 1, 0, 1, 1]}, "max_joint_speed: expected finite numbers > 0"),
                          ({"max_joint_speed": [10, 1, float("nan"), 1, 1]}, "max_joint_speed"),
                          ({"joint_state_margin_s": -0.1}, "joint_state_margin_s: expected a finite number >= 0")):
        with pytest.raises(SettingsError, match=re.escape(fragment)):
            ServiceConfig.from_dict({"instruments": [{"name": "left", **bad}]})
    # one value per joint: judged against the instrument's description, once it is known
    raw = {"instruments": [{"name": "left", "max_joint_speed": [10, 1, 1, 1]}]}
    (short,) = ServiceConfig.from_dict(raw).instruments
    with pytest.raises(SettingsError, match=re.escape("max_joint_speed: expected 5 values, one per joint")):
        short.resolved(INST)
    assert InstrumentSettings("left").resolved(INST).max_joint_speed == (50.0, 6.0, 6.0, 6.0, 6.0)


# -- conflation and counting -------------------------------------------------------------------------


def test_the_newest_of_a_batch_is_solved_and_each_older_one_becomes_a_dropped_record():
    batch = conflate([5, 6, 7, 8], dropped_before=10)
    assert batch.newest == 8 and batch.count == Count(dropped=3)
    assert [(seq, msgpack.unpackb(r.data)) for seq, r in batch.dropped] == [
        (5, {"superseded_by": 8, "dropped_total": 11}), (6, {"superseded_by": 8, "dropped_total": 12}),
        (7, {"superseded_by": 8, "dropped_total": 13})]
    for _, r in batch.dropped:
        check_schema("record_dropped", msgpack.unpackb(r.data))
    alone = conflate([3], dropped_before=0)
    assert alone.newest == 3 and alone.dropped == () and alone.count == Count()


def test_each_event_counts_once_for_the_totals_and_the_window(handler):
    tally = Tally()
    tally.add(handler.handle(request("c-1", Q_GOAL), "target", 1, home()).count)
    tally.add(handler.handle(request("c-2", Q_FAR), "target", 2, home()).count)
    tally.add(handler.answer(b"\xc1", "target", TARGET_KEY, 3, home()).count)
    tally.add(conflate([1, 2, 3], 0).count)
    window = tally.take_window()
    for c in (tally.totals, window):
        assert (c.requests, c.reached, c.unreachable, c.failed, c.rejected, c.dropped) == (3, 1, 1, 0, 1, 2)
        assert c.solve_us == [250.0, 250.0] and c.commands > 0
    assert tally.take_window() == Counters()
    assert tally.totals.requests == 3
    status = msgpack.unpackb(status_reply("left", "m", tally.as_dict()))
    assert status == {"instrument": "left", "model": "m", "requests": 3, "reached": 1, "unreachable": 1,
                      "timed_out": 0, "failed": 0, "rejected": 1, "dropped": 2, "commands": tally.totals.commands,
                      "solve_us_p50": 250.0, "solve_us_p99": 250.0, "busy_us_p50": 0.0, "busy_us_p99": 0.0,
                      "busy_us_max": 0.0}


def test_the_totals_keep_the_newest_solve_times_only():
    totals = Counters()
    for k in range(11):
        totals.add(Count(requests=1, verdict="reached", solve_us=float(k)), keep_solves=10)
    assert totals.solve_us == [5.0, 6.0, 7.0, 8.0, 9.0, 10.0] and totals.requests == totals.reached == 11


def test_the_same_request_from_the_same_state_gives_the_same_bytes(solver, workspace):
    one = RequestHandler(solver, SETTINGS, workspace, fake_clock()).handle(request("b", Q_GOAL), "solve", 1, home())
    two = RequestHandler(solver, SETTINGS, workspace, fake_clock()).handle(request("b", Q_GOAL), "solve", 1, home())
    assert [r.data for r in one.records] == [r.data for r in two.records]


# -- --require-recording: the recorder's state is an input -----------------------------------------


def failing_recording(since_ns: int = 0) -> RecordingState:
    return RecordingState().failing("disk full (ENOSPC: No space left on device): recordings/x.mcap", since_ns)


def test_with_require_recording_a_failing_recording_rejects_targets_and_solves_before_anything_is_solved(
        solver, workspace):
    strict = RequestHandler(solver, SETTINGS, workspace, fake_clock(), require_recording=True)
    payload = pack(target_msg("r-1", Q_GOAL))
    for source, key in (("target", TARGET_KEY), ("solve", SOLVE_KEY)):
        out = strict.answer(payload, source, key, 3_000_000_000, home(), failing_recording(since_ns=1_000_000_000))
        assert body(out)["status"] == "rejected" and body(out)["id"] == "r-1" and not out.ok
        assert body(out)["message"] == ("recording: recording impossible for 2 s (disk full (ENOSPC: No space left "
                                        "on device): recordings/x.mcap); refused until it recovers "
                                        "(--require-recording)")
        assert out.commands == () and out.commanded_q is None and out.count == Count(requests=1, rejected=1)
        (kind, rec), = records(out)  # refused with its reason; no result recorded (replay: nothing to compare)
        assert kind == "rejected" and rec["field"] == "recording" and rec["key"] == key
    bad = strict.answer(b"\xc1", "target", TARGET_KEY, 1, home(), failing_recording())
    assert body(bad)["message"].startswith("recording: ")  # the same rule for every input: nothing decoded first


def test_with_require_recording_a_working_recording_serves_and_without_it_a_failing_one_serves_too(solver, workspace):
    payload = pack(target_msg("r-2", Q_GOAL))
    strict = RequestHandler(solver, SETTINGS, workspace, fake_clock(), require_recording=True)
    default = RequestHandler(solver, SETTINGS, workspace, fake_clock())
    for out in (strict.answer(payload, "target", TARGET_KEY, 1, home(), RecordingState(file="x.mcap")),
                strict.answer(payload, "target", TARGET_KEY, 1, home()),  # no recorder state given: served
                default.answer(payload, "target", TARGET_KEY, 1, home(), failing_recording())):
        assert body(out)["status"] == "reached" and out.commands
    recovered = failing_recording().recovered("y.mcap")
    assert body(strict.answer(payload, "solve", SOLVE_KEY, 1, home(), recovered))["status"] == "reached"


def test_the_recording_state_is_one_value_failing_keeps_its_start_and_recovery_clears_it():
    s = RecordingState(file="a.mcap")
    assert s.ok and s.describe(0) == "recording to a.mcap"
    f = s.failing("I/O error", 5_000_000_000).failing("disk full", 9_000_000_000)
    assert (f.ok, f.cause, f.since_ns, f.failures, f.file) == (False, "disk full", 5_000_000_000, 1, None)
    assert f.describe(8_000_000_000).startswith("recording fails for 3 s: disk full")
    r = f.recovered("b.mcap")
    assert (r.ok, r.cause, r.since_ns, r.failures, r.file) == (True, None, None, 1, "b.mcap")
    status = msgpack.unpackb(status_reply("left", "m", {}, f.as_dict()))
    assert status["recording"]["ok"] is False and status["recording"]["cause"] == "disk full"
