"""The encoding half of the wire codec: every map the service sends or records, built and packed here.

Decoding lives in :mod:`service.edge.wire`. A :class:`Message` keeps the map (to read, to test) with its
msgpack bytes, packed once: the bytes published are the bytes recorded. Field order is part of the
bytes, so each builder lists its fields in the order the schemas (``schemas/``) and past recordings have.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack

from service.edge.wire import WireError, pack


@dataclass(frozen=True, slots=True)  # slots: one is built per joint command, on the path to the robot
class Message:
    """A map as it goes out. :param body: the map (not to be changed: ``data`` is packed from it).
    :param data: its msgpack bytes."""

    body: dict[str, Any]
    data: bytes

    @classmethod
    def of(cls, body: dict[str, Any]) -> Message:
        return cls(body, pack(body))


@dataclass(frozen=True, slots=True)
class Record:
    """One record for the recording: its kind (``start``, ``joints``, ``result``, ``rejected``, ``dropped``,
    the topic ``/endo_ik/<instrument>/<kind>``) and its msgpack bytes."""

    kind: str
    data: bytes


@dataclass(frozen=True)
class Answerer:
    """Who answers, as every IKResult names it. :param solver: the solver's name for rejections (a solved
    result names the solver that produced it). :param model: the model id. :param instrument: the instrument id."""

    solver: str
    model: str
    instrument: str


def joint_commands(rid: str | int, rows: list[list[float]], steps: Iterable[int], stamp: Callable[[], int]
                   ) -> tuple[Message, ...]:
    """The JointCommands of a path: for each index of ``steps``, the path row ``rows[k]`` (``(J,)`` mm then rad),
    ``final`` on the path's last row, stamped by ``stamp()`` (service time, ns) as it is built.

    One packer for the whole path (msgpack's ``packb`` makes one per call)."""
    packer = msgpack.Packer(use_bin_type=True)  # per call: the workers and Zenoh's threads build at once
    last = len(rows) - 1
    out = []
    for k in steps:
        body = {"id": rid, "step": k, "q": rows[k], "final": k == last, "stamp_ns": stamp()}
        out.append(Message(body, packer.pack(body)))
    return tuple(out)


def ik_result(
    who: Answerer, *, rid: str | int, status: str, q: list[float], q_start: list[float], start_source: str,
    position_error_mm: float, orientation_error_deg: float | None, steps: int, commanded: bool, solve_time_us: float,
    solver: str, message: str, stamp_ns: int, goal: str = "pose", pointing_error_deg: float | None = None,
    roll_error_deg: float | None = None, limited_by: str | None = None, prefer: str = "any",
    prefer_applied: bool = False,
) -> Message:
    """The IKResult of a solved request (``status`` reached, unreachable, timed_out or failed); q's in mm then rad;
    the orientation error split into pointing and roll (:func:`service.core.goals.orientation_parts_deg`), and for
    an unreachable or timed-out answer the component that limited it; the preference served and whether it chose
    the answer (:mod:`service.core.goals`)."""
    return Message.of({
        "id": rid, "status": status, "q": q, "q_start": q_start, "start_source": start_source,
        "position_error_mm": position_error_mm, "orientation_error_deg": orientation_error_deg,
        "pointing_error_deg": pointing_error_deg, "roll_error_deg": roll_error_deg, "goal": goal,
        "limited_by": limited_by, "prefer": prefer, "prefer_applied": prefer_applied, "steps": steps,
        "commanded": commanded, "solve_time_us": solve_time_us, "solver": solver, "model": who.model,
        "instrument": who.instrument, "message": message, "stamp_ns": stamp_ns,
    })


def rejected_result(who: Answerer, rid: str | int | None, message: str, stamp_ns: int) -> Message:
    """The IKResult ``rejected``: nothing solved, nothing moved; ``message`` says why."""
    return Message.of({
        "id": rid, "status": "rejected", "q": None, "q_start": None, "start_source": None,
        "position_error_mm": None, "orientation_error_deg": None, "prefer": None, "steps": 0, "commanded": False,
        "solve_time_us": 0.0, "solver": who.solver, "model": who.model, "instrument": who.instrument,
        "message": message, "stamp_ns": stamp_ns,
    })


def start_record(
    rid: str | int, q_start: list[float], start_source: str, position_mm: float, orientation_deg: float,
    allow_approximate: bool, source: str, received_ns: int, deadline_us: float | None = None,
    max_steps: int | None = None, prefer: str = "any",
) -> Record:
    """How a solve began (RecordStart): replay solves the request again from it, with this tolerance (mm, deg),
    the preference served, and, when it had a deadline, the step budget it was given (``max_steps``)."""
    body: dict[str, Any] = {
        "id": rid, "q_start": q_start, "start_source": start_source,
        "tolerance": {"position_mm": position_mm, "orientation_deg": orientation_deg},
        "allow_approximate": allow_approximate, "source": source, "received_ns": received_ns, "prefer": prefer,
    }
    if deadline_us is not None:
        body |= {"deadline_us": deadline_us, "max_steps": max_steps}
    return Record("start", pack(body))


def rejected_record(rid: str | int | None, key: str, err: WireError, payload: bytes | None = None) -> Record:
    """A refused input (RecordRejected); ``payload`` (hex in the record) only for inputs the request channel
    does not hold (joint states)."""
    return Record("rejected", pack({
        "id": rid, "key": key, "field": err.field, "problem": err.problem, "message": str(err),
        "payload": payload.hex() if payload is not None else None,
    }))


def dropped_record(superseded_by: int, dropped_total: int) -> Record:
    """A target dropped by conflation (RecordDropped): the newer one's sequence and the instrument's total."""
    return Record("dropped", pack({"superseded_by": superseded_by, "dropped_total": dropped_total}))


def status_body(instrument: str, model: str, counters: Mapping[str, Any],
                recording: Mapping[str, Any] | None = None,
                acceptance: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``…/status`` map: the instrument, its model, how the model was accepted for it
    (:meth:`~service.solvers.acceptance.Acceptance.to_dict`: by its family, or by measurement and its figure), its
    counters and the recording's health (:meth:`~service.edge.recording_state.RecordingState.as_dict`: ``ok``,
    ``cause``, ``since_ns``, records lost and pending)."""
    body = {"instrument": instrument, "model": model, **({"acceptance": dict(acceptance)} if acceptance else {}),
            **counters}
    if recording is not None:
        body["recording"] = dict(recording)
    return body


def status_reply(instrument: str, model: str, counters: Mapping[str, Any],
                 recording: Mapping[str, Any] | None = None) -> bytes:
    """The ``…/status`` payload, msgpack (:func:`status_body`)."""
    return pack(status_body(instrument, model, counters, recording))
