"""The request handler: a request in, everything the node must send and record out, as one value.

Pure: no Zenoh, no threads, no I/O, no sleeps. Time comes from a :class:`Clock` (tests pass their own),
the instrument's state comes in as an :class:`InstrumentState` and what changes it goes out in the
:class:`Outcome`, which the node (:mod:`service.edge.node`) applies, sends and records. The rules are
the README's "One request": start state, tolerance, verdict, what is commanded, and the records.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Protocol

import numpy as np

from service.core.goals import Goal, freedom, limited_by
from service.core.kernels.kinematics import orientation_parts_deg, rows_within_limits
from service.core.kernels.layout import chain_array
from service.core.kinematics import Array, Instrument
from service.core.rotations import quaternion_from_matrix
from service.core.types import Prefer
from service.edge.config import InstrumentSettings
from service.edge.counters import Count
from service.edge.messages import (
    Answerer,
    Message,
    Record,
    dropped_record,
    ik_result,
    joint_commands,
    rejected_record,
    rejected_result,
    start_record,
)
from service.edge.recording_state import RecordingState
from service.edge.wire import (
    JSON,
    MSGPACK,
    RequestedTolerance,
    TargetRequest,
    WireError,
    Workspace,
    decode_message,
    decode_target,
    floats,
    json_bytes,
    pack,
    request_id_of,
)
from service.solvers.result import SolveResult, Tolerance


class ServedSolver(Protocol):
    """What the handler needs of a solver (:class:`~service.solvers.policy.PolicySolver` is one)."""

    name: str
    model_id: str
    instrument: Instrument
    tolerance: Tolerance
    @property
    def goals(self) -> tuple[Goal, ...]: ...

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose", max_steps: int | None = None, prefer: Prefer | None = None) -> SolveResult: ...

    def model_for(self, goal: Goal) -> str:
        """The id of the model that solves ``goal``."""
        ...

    def step_cost_us(self, goal: Goal = "pose") -> float:
        """What one step of ``goal``'s loop costs, µs (a deadline's step budget is ``deadline / this``)."""
        ...


@dataclass(frozen=True)
class Clock:
    """Where the handler's time comes from. :param wall_ns: stamps, ns since the Unix epoch.
    :param perf_ns: a monotonic counter, ns, for the solve time."""

    wall_ns: Callable[[], int] = time.time_ns
    perf_ns: Callable[[], int] = time.perf_counter_ns


@dataclass(frozen=True, slots=True)
class InstrumentState:
    """What the next solve may start from. :param last_commanded: ``(J,)`` the last q commanded (at start: home),
    mm then rad. :param measured: ``(J,)`` the latest joint state the robot reported, or ``None``.
    :param measured_ns: when ``measured`` was accepted (the handler's ``Clock.perf_ns``), or, before any was,
    when the service started: what the next joint state's speed bound counts from."""

    last_commanded: Array
    measured: Array | None = None
    measured_ns: int = 0

    @classmethod
    def home(cls, settings: InstrumentSettings, started_ns: int = 0) -> InstrumentState:
        return cls(np.array(settings.home_q, dtype=np.float64), measured_ns=started_ns)

    def with_measured(self, q: Array, at_ns: int | None = None) -> InstrumentState:
        return replace(self, measured=np.array(q, dtype=np.float64),
                       measured_ns=self.measured_ns if at_ns is None else at_ns)

    def with_command(self, q: Array) -> InstrumentState:
        return InstrumentState(np.array(q, dtype=np.float64), self.measured, self.measured_ns)


Sent = tuple[int, Array, int]  # a joint command sent: path index, q (J,), stamp_ns


@dataclass(frozen=True, slots=True)
class Outcome:
    """Everything one request leads to, in the order the node acts on it.

    :param result: the IKResult to publish (and reply with); ``None`` for inputs answered to nobody (joint states).
    :param commands: the JointCommands to publish, in order, before the result.
    :param head: the records before the commands' and the result's: ``start`` for a solve, ``rejected`` for
        a refusal (see :attr:`records`).
    :param count: what it adds to the counters.
    :param commanded_q: ``(J,)`` the new last commanded q, or ``None`` when nothing moved.
    :param path: ``(n, J)`` the path the commands were taken from (``None`` when nothing moved).
    :param target2base: ``(4, 4)`` the target, mm, when there was one.
    :param alarm: why a solution was withheld by the last line of defence (to log), else ``None``.
    :param result_recorded: whether the result is recorded too (not for a busy query: it was never a request).
    """

    result: Message | None
    commands: tuple[Message, ...] = ()
    head: tuple[Record, ...] = ()
    count: Count = field(default_factory=Count)
    commanded_q: Array | None = None
    path: Array | None = None
    target2base: Array | None = None
    alarm: str | None = None
    result_recorded: bool = True

    @property
    def records(self) -> tuple[Record, ...]:
        """What to write once everything is sent, in order, under the request's sequence: the head (``start``
        or ``rejected``), each command's bytes (``joints``), the result's (``result``).

        Built on demand: the node asks after sending, so none of it delays the commands."""
        joints = tuple(Record("joints", c.data) for c in self.commands)
        result = (Record("result", self.result.data),) if self.result is not None and self.result_recorded else ()
        return self.head + joints + result

    @property
    def sent(self) -> list[Sent]:
        """Each command's path index, q ``(J,)`` and stamp (for the viewer channels); built on demand."""
        if self.path is None:
            return []
        path = self.path
        return [(c.body["step"], path[c.body["step"]], c.body["stamp_ns"]) for c in self.commands]

    @property
    def request_id(self) -> str | int | None:
        """The id the result echoes (``None``: no result, or no usable id)."""
        return self.result.body["id"] if self.result is not None else None

    @property
    def ok(self) -> bool:
        """Whether a query is answered ``reply`` (else ``reply_err``: the request was rejected)."""
        return self.result is not None and self.result.body["status"] != "rejected"


def start_of(request: TargetRequest, state: InstrumentState) -> tuple[Array, str]:
    """The start q ``(J,)`` and its source: the request's seed, else the measured joint state, else the last command."""
    if request.seed is not None:
        return request.seed, "seed"
    if state.measured is not None:
        return state.measured, "joint_state"
    return state.last_commanded.copy(), "last_command"


def joint_state_jump(q: Array, state: InstrumentState, now_ns: int, settings: InstrumentSettings,
                     joint_types: tuple[str, ...]) -> WireError | None:
    """Why a measured ``q`` ``(J,)`` cannot be the instrument's, else ``None``: a joint moved farther than
    ``settings.max_joint_speed`` allows in the time since the previous accepted joint state (before any: from the
    last commanded q, since the start), plus ``joint_state_margin_s``. Times are the handler's ``perf_ns``."""
    first = state.measured is None
    reference = state.last_commanded if state.measured is None else state.measured
    elapsed_s = max(now_ns - state.measured_ns, 0) / 1e9
    speed = np.asarray(settings.max_joint_speed, dtype=np.float64)
    allowed = speed * (elapsed_s + settings.joint_state_margin_s)
    moved = np.abs(np.asarray(q, dtype=np.float64) - reference)
    over = np.flatnonzero(~(moved <= allowed))
    if over.size == 0:
        return None
    j = int(over[0])
    unit = "mm" if joint_types[j] == "prismatic" else "rad"
    since = "the last commanded q, since the start" if first else "the previous joint state"
    return WireError(f"q[{j}]", f"moved {moved[j]:.4g} {unit} from {since} in {elapsed_s * 1e3:.4g} ms; the joint "
                                f"moves at most {allowed[j]:.4g} {unit} in that time ({speed[j]:g} {unit}/s, "
                                f"{settings.joint_state_margin_s * 1e3:g} ms margin): not used as a start")


def merged_tolerance(model: Tolerance, asked: RequestedTolerance | None) -> Tolerance:
    """The reach tolerance of a request: a bound the request leaves out stays the model's."""
    if asked is None:
        return model
    return Tolerance(model.position_mm if asked.position_mm is None else asked.position_mm,
                     model.orientation_deg if asked.orientation_deg is None else asked.orientation_deg)


def may_move(status: str, allow_approximate: bool) -> bool:
    """The verdict's rule: ``reached`` moves; ``unreachable`` and ``timed_out`` only with ``allow_approximate``;
    ``failed`` never."""
    return status == "reached" or (status in ("unreachable", "timed_out") and allow_approximate)


def step_budget(deadline_us: float, step_cost_us: float) -> int:
    """The policy steps a deadline allows: ``deadline_us / step_cost_us``, at least one."""
    return max(1, int(deadline_us // step_cost_us))


def is_near(r: SolveResult, settings: InstrumentSettings) -> bool:
    """Whether the target was within the near bounds of the start tip (the errors the solver measured there)."""
    return bool(r.start_position_error_mm <= settings.near_position_mm
                and r.start_orientation_error_deg <= settings.near_orientation_deg)


def commanded_steps(path_length: int, near: bool) -> Sequence[int]:
    """Path indices to command: near (or a path of the start alone) → the final one only; else 1 … last."""
    last = path_length - 1
    return [last] if near or path_length == 1 else range(1, path_length)


def verdict_message(r: SolveResult, commanded: bool) -> str:
    """The IKResult's ``message`` for a solved request."""
    steps = f"{r.steps} step{'' if r.steps == 1 else 's'}"
    if r.status == "reached":
        return f"reached in {steps}"
    if r.status in ("unreachable", "timed_out"):
        why = "deadline reached: best so far" if r.status == "timed_out" else "best effort"
        return (f"{why} after {steps}: {r.position_error_mm:.3g} mm, "
                f"{r.orientation_error_deg:.3g}° from the target; "
                + ("commanded (allow_approximate)" if commanded else "not commanded"))
    return "no usable solution; the instrument does not move"


def payload_id(payload: bytes, encoding: str | None = None) -> str | int | None:
    """The id of a payload that may not decode, for its rejection to echo (``None``: none usable); ``encoding``
    as :func:`~service.edge.wire.decode_message` (``None``: by content)."""
    try:
        return request_id_of(decode_message(payload, encoding))
    except WireError:
        return None


def unrecorded_problem(recording: RecordingState, now_ns: int) -> str:
    """Why a request is refused under ``--require-recording`` while the recording fails."""
    return (f"recording impossible for {recording.failing_for_s(now_ns):.0f} s ({recording.cause}); "
            "refused until it recovers (--require-recording)")


@dataclass(frozen=True)
class Conflation:
    """A batch of targets taken at once: the newest is solved, each older one is dropped.

    :param newest: the sequence number of the target to solve.
    :param dropped: ``(sequence, dropped record)`` of each older target, oldest first.
    :param count: the drops, to count before the newest is answered (status then sees them).
    """

    newest: int
    dropped: tuple[tuple[int, Record], ...]
    count: Count


def conflate(sequences: Sequence[int], dropped_before: int) -> Conflation:
    """The accounting of a batch (sequence numbers, oldest first), after ``dropped_before`` drops on this instrument."""
    newest, older = sequences[-1], sequences[:-1]
    dropped = tuple((s, dropped_record(newest, dropped_before + k + 1)) for k, s in enumerate(older))
    return Conflation(newest, dropped, Count(dropped=len(older)))


@dataclass(frozen=True)
class RequestHandler:
    """One instrument's rules. :param solver: solves targets. :param settings: near bounds, home.
    :param workspace: where targets are accepted. :param clock: time (the system's unless a test gives its own).
    :param require_recording: refuse targets and solves while the recording fails (fail closed)."""

    solver: ServedSolver
    settings: InstrumentSettings
    workspace: Workspace
    clock: Clock = Clock()
    require_recording: bool = False

    def __post_init__(self) -> None:  # the home and speed bounds of this solver's instrument, filled in and checked
        object.__setattr__(self, "settings", self.settings.resolved(self.solver.instrument))

    @cached_property
    def _chain(self) -> Array:
        """The instrument for the compiled kinematics (:func:`~service.core.kernels.layout.chain_array`)."""
        return chain_array(self.solver.instrument)

    @cached_property
    def _answerers(self) -> dict[Goal, Answerer]:
        """Who the results of each goal name: :attr:`answerer` with the goal's model."""
        return {goal: replace(self.answerer, model=self.solver.model_for(goal)) for goal in self.solver.goals}

    @cached_property
    def answerer(self) -> Answerer:
        """Who the results name (the solver, its model, the instrument: fixed for the handler's life)."""
        return Answerer(self.solver.name, self.solver.model_id, self.settings.name)

    def answer(self, payload: bytes, source: str, key: str, received_ns: int, state: InstrumentState,
               recording: RecordingState | None = None, encoding: str | None = None) -> Outcome:
        """A request's bytes (``source`` target|solve, received on ``key``) decoded, then solved or rejected.

        :param encoding: how to read the bytes: the sample's Zenoh encoding or a format, msgpack or json
            (:func:`~service.edge.wire.decode_message`; ``None``: by content).
        :param recording: the recording's health; with :attr:`require_recording`, a failing one rejects the
            request before anything else (nothing is solved, nothing moves)."""
        if self.require_recording and recording is not None and not recording.ok:
            return self.unrecorded(payload, key, recording, received_ns)
        try:
            request = decode_target(payload, self.solver.instrument, self.workspace, encoding, self.solver.goals)
        except WireError as err:
            return self.reject(payload, err, key, encoding)
        return self.handle(request, source, received_ns, state)

    def warm_up(self) -> list[Outcome]:
        """Answer, and forget, one request of every kind a client can send (each goal the solver serves, near and
        far, reached and beyond reach, with a seed, approximate allowed, msgpack and JSON), so that every kernel
        the answers reach is compiled (or loaded from its cache) before the service says it is ready.

        :returns: the outcomes, in the order asked (nothing is sent or recorded).
        """
        inst = self.solver.instrument
        state = InstrumentState.home(self.settings, self.clock.perf_ns())
        home = np.asarray(self.settings.home_q, dtype=np.float64)
        near = inst.fk(inst.clamp(home + 0.01 * (inst.upper - inst.lower)))
        away = inst.fk(inst.clamp(home + 0.3 * (inst.upper - inst.lower)))
        beyond = inst.fk(home).copy()
        beyond[:3, 3] = self.workspace.upper_mm  # a corner of the box the decoder accepts: beyond reach
        requests: list[dict[str, object]] = []
        for goal in self.solver.goals:  # measured now: a deadline's step budget needs it
            self.solver.step_cost_us(goal)
        for i, T in enumerate((near, away, beyond)):
            pose = {"position": T[:3, 3].tolist(), "orientation": quaternion_from_matrix(T[:3, :3]).tolist()}
            requests.append({"id": f"warm-{i}", **pose, "allow_approximate": True})
            requests.append({"id": f"warm-deadline-{i}", **pose, "allow_approximate": True, "deadline_us": 50.0})
            requests.append({"id": f"warm-seed-{i}", **pose, "seed": inst.clamp(home + 0.2).tolist()})
            if "position" in self.solver.goals:
                requests.append({"id": f"warm-position-{i}", "position": pose["position"]})
                requests.append({"id": f"warm-position-smooth-{i}", "position": pose["position"], "prefer": "smooth"})
            if "position_priority" in self.solver.goals:
                requests.append({"id": f"warm-priority-{i}", **pose, "priority": "position"})
            if freedom("pose", inst.dof):  # the preferences' finish (one kernel for both) compiled, where it runs
                requests.append({"id": f"warm-smooth-{i}", **pose, "prefer": "smooth"})
        outcomes = []
        for n, request in enumerate(requests):
            payload = json_bytes(request) if n % 2 else pack(request)
            outcomes.append(self.answer(payload, "solve", "warm-up", 0, state, encoding=JSON if n % 2 else MSGPACK))
        return outcomes

    def handle(self, request: TargetRequest, source: str, received_ns: int, state: InstrumentState) -> Outcome:
        """Solve a valid request from its start state and decide what is commanded."""
        q_start, start_source = start_of(request, state)
        tol = merged_tolerance(self.solver.tolerance, request.tolerance)
        deadline = request.deadline_us if request.deadline_us is not None else self.settings.deadline_us
        budget = step_budget(deadline, self.solver.step_cost_us(request.goal)) if deadline is not None else None
        prefer = request.prefer or self.settings.prefer
        t0 = self.clock.perf_ns()
        r = self.solver.solve(request.target2base, q_start, tolerance=tol, goal=request.goal, max_steps=budget,
                              prefer=prefer)
        solve_us = (self.clock.perf_ns() - t0) / 1e3
        listed = floats(q_start)  # one list for both maps
        start = start_record(request.id, listed, start_source, tol.position_mm, tol.orientation_deg,
                             request.allow_approximate, source, received_ns, deadline, budget, prefer)
        steps, alarm = self._steps(request, r)
        # Python floats, one conversion for the whole path
        commands = joint_commands(request.id, r.path.tolist(), steps, self.clock.wall_ns) if steps else ()
        commanded = bool(commands)
        # a position goal has no orientation to be off from, a failed solve no usable q: their parts are null
        oriented = request.goal != "position"
        pointing, roll = orientation_parts_deg(np.ascontiguousarray(r.q, dtype=np.float64), request.target2base,
                                               self._chain) if oriented and r.status != "failed" else (None, None)
        result = ik_result(
            self._answerers[request.goal], rid=request.id, status=r.status, q=floats(r.q), q_start=listed,
            start_source=start_source, position_error_mm=r.position_error_mm,
            orientation_error_deg=r.orientation_error_deg if oriented else None, steps=r.steps, commanded=commanded,
            solve_time_us=solve_us,
            solver=r.solver, message=verdict_message(r, commanded), stamp_ns=self.clock.wall_ns(),
            goal=request.goal, pointing_error_deg=pointing, roll_error_deg=roll,
            limited_by=limited_by(request.goal, r.position_error_mm, r.orientation_error_deg, tol.position_mm,
                                  tol.orientation_deg) if r.status in ("unreachable", "timed_out") else None,
            prefer=prefer, prefer_applied="prefer_iterations" in r.info,
        )
        return Outcome(
            result, commands, (start,), Count(requests=1, verdict=r.status, commands=len(commands), solve_us=solve_us),
            commanded_q=r.path[-1].copy() if commanded else None, path=r.path if commanded else None,
            target2base=request.target2base, alarm=alarm,
        )

    def _steps(self, request: TargetRequest, r: SolveResult) -> tuple[Sequence[int], str | None]:
        """The path indices to command (none when nothing may move) and, when a path is withheld, why."""
        if not may_move(r.status, request.allow_approximate):
            return (), None
        path = np.ascontiguousarray(r.path, dtype=np.float64)
        # The last line of defence: nothing non-finite or outside the limits leaves this process, whatever
        # the solver returned (rows_within_limits is False for NaN and inf, and for a path of another shape).
        if path.ndim != 2 or not rows_within_limits(path, self._chain):
            return (), "produced a path outside the limits (or not finite); not commanded"
        return commanded_steps(len(path), is_near(r, self.settings)), None

    def reject(self, payload: bytes, err: WireError, key: str, encoding: str | None = None) -> Outcome:
        """A request refused by the decoder: the IKResult ``rejected`` (to publish and reply) and its records."""
        rid = payload_id(payload, encoding)
        result = rejected_result(self.answerer, rid, str(err), self.clock.wall_ns())
        return Outcome(result, head=(rejected_record(rid, key, err),), count=Count(requests=1, rejected=1))

    def unrecorded(self, payload: bytes, key: str, recording: RecordingState, received_ns: int) -> Outcome:
        """A request refused because it cannot be recorded (``--require-recording``): replied ``rejected``,
        counted; recorded (once recording recovers, if held) as refused with its bytes but, as a busy query,
        without its result: the refusal says nothing of the input, so replay has no verdict to compare."""
        rid = payload_id(payload)
        err = WireError("recording", unrecorded_problem(recording, received_ns))
        result = rejected_result(self.answerer, rid, str(err), self.clock.wall_ns())
        return Outcome(result, head=(rejected_record(rid, key, err),), count=Count(requests=1, rejected=1),
                       result_recorded=False)

    def busy(self, key: str, message: str) -> Outcome:
        """A query refused because too many wait: replied ``rejected``, recorded as refused, never solved."""
        result = rejected_result(self.answerer, None, message, self.clock.wall_ns())
        return Outcome(result, head=(rejected_record(None, key, WireError("payload", message)),),
                       count=Count(rejected=1), result_recorded=False)

    def accept_joint_state(self, q: Array, state: InstrumentState) -> InstrumentState:
        """The state with a decoded joint state ``q`` ``(J,)`` as the measured one, received now.

        :raises WireError: when ``q`` jumps farther than the instrument can move (:func:`joint_state_jump`):
            the state is unchanged and the node refuses it (:meth:`refuse_joint_state`).
        """
        now_ns = self.clock.perf_ns()
        err = joint_state_jump(q, state, now_ns, self.settings, self.solver.instrument.joint_types)
        if err is not None:
            raise err
        return state.with_measured(q, now_ns)

    def refuse_joint_state(self, payload: bytes, err: WireError, key: str) -> Outcome:
        """A joint state refused (it does not decode, or :meth:`accept_joint_state` refused its jump): answered to
        nobody; recorded with its bytes (the request channel holds none)."""
        return Outcome(None, head=(rejected_record(None, key, err, payload),), count=Count(rejected=1))

    def rejection(self, message: str) -> Message:
        """An IKResult ``rejected`` with no id (an internal error, the service stopping)."""
        return rejected_result(self.answerer, None, message, self.clock.wall_ns())
