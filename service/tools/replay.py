"""Replay recordings: re-solve every recorded request with today's model, or check the recording's own claims.

A recording (see :mod:`service.edge.recorder`) groups records by their MCAP ``sequence``: a request's bytes,
its start state, its joint commands, its result, a rejection or a drop. A request's bytes are read in the
format its channel names (``message_encoding`` msgpack or json: how the service read them); every other
record is msgpack. Replay reads every complete record (a file cut short by a crash replays up to its last
complete chunk), then for each request:

- **re-solve** (default): decode the recorded bytes with today's validator and solve from the recorded
  start state with the recorded tolerance; compare status, final q, errors and path length (steps)
  with the recorded result. A rejected request must be rejected again, for the same reason.
- **check** (``--check``): recompute the forward kinematics of every recorded joint command and result
  and verify what the recording claims: q finite and inside the limits, the reported errors those q
  gives against the recorded target, ``reached`` within the recorded tolerance, consecutive path steps
  within the step size, the last command equal to the result, nothing commanded for a refused,
  failed or (without ``allow_approximate``) unreachable request.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from mcap.records import Channel

from service.core.description import InstrumentDescription, parse_description
from service.core.formulation import Formulation, step_sizes
from service.core.goals import goal_met, orientation_parts_deg
from service.core.kinematics import Instrument, orientation_error_deg, position_error_mm
from service.edge.mcap_files import read_complete_records
from service.edge.wire import JSON, MAX_PAYLOAD_BYTES, MSGPACK, WireError, Workspace, decode_target
from service.solvers.acceptance import Acceptance, Measurement, accept, same_figure
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance


class UnreadableRecording(Exception):
    """A file that holds no MCAP data at all (not MCAP, or cut before its first record)."""


@dataclass
class Request:
    """Everything recorded under one sequence number."""

    file: str
    sequence: int
    instrument: str
    source: str | None = None
    payload: bytes | None = None
    encoding: str = MSGPACK  # the request's format (its channel's message_encoding: msgpack or json)
    start: dict[str, Any] | None = None
    commands: list[dict[str, Any]] = field(default_factory=list)
    result: dict[str, Any] | None = None
    rejected: dict[str, Any] | None = None
    dropped: dict[str, Any] | None = None


@dataclass
class Recording:
    path: Path
    truncated: bool
    metadata: dict[str, dict[str, str]]
    requests: list[Request]


def read_recording(path: Path) -> Recording:
    """Group a recording's records by request.

    :raises UnreadableRecording: when the file holds no MCAP record at all.
    """
    try:
        _, channels, messages, metas, truncated = read_complete_records(path)
    except OSError as exc:
        raise UnreadableRecording(f"{path}: {exc}") from None
    if not channels and not metas:
        raise UnreadableRecording(f"{path}: no MCAP records (not an MCAP file, or cut before its first record)")
    by_channel = {c.id: c for c in channels}
    requests: dict[tuple[str, int], Request] = {}
    for m in messages:
        channel = by_channel.get(m.channel_id)
        if channel is None:
            continue
        parts = channel.topic.strip("/").split("/")
        if len(parts) != 3 or parts[0] != "endo_ik":
            continue
        instrument, kind = parts[1], parts[2]
        req = requests.setdefault((instrument, m.sequence), Request(path.name, m.sequence, instrument))
        if kind == "request":
            req.payload, req.source, req.encoding = m.data, channel.metadata.get("source"), channel.message_encoding
            continue
        body = _body(channel, m.data)
        if kind == "start":
            req.start = body
        elif kind == "joints":
            req.commands.append(body)
        elif kind == "result":
            req.result = body
        elif kind == "rejected":
            req.rejected = body
        elif kind == "dropped":
            req.dropped = body
    metadata = {meta.name: dict(meta.metadata) for meta in metas}
    return Recording(path, truncated, metadata, sorted(requests.values(), key=lambda r: r.sequence))


def _body(channel: Channel, data: bytes) -> Any:
    """A record's map, in its channel's message encoding (the service writes msgpack)."""
    return json.loads(data) if channel.message_encoding == JSON else msgpack.unpackb(data)


def is_joint_state(req: Request) -> bool:
    """A refused joint state: recorded with its reason, but not a request (nothing was asked, nothing to replay)."""
    return req.payload is None and req.result is None and req.rejected is not None


@dataclass(frozen=True)
class ReplayTolerance:
    """How far a re-solve may differ and still count as matching.

    :param q: largest joint difference (mm or rad).
    :param position_mm: largest difference of the position error.
    :param orientation_deg: largest difference of the orientation error.
    :param steps: largest difference in path length.
    """

    q: float = 1e-6
    position_mm: float = 1e-6
    orientation_deg: float = 1e-6
    steps: int = 0


@dataclass
class Replayed:
    """One replayed request and its verdict: ``identical``, ``within``, ``changed``, ``dropped``, ``incomplete`` (or,
    with ``--check``, ``checked``)."""

    file: str
    sequence: int
    instrument: str
    id: Any
    verdict: str
    detail: str = ""
    dq: float = 0.0  # the largest joint difference, mm or rad
    dposition_mm: float = 0.0  # the position errors' difference
    dorientation_deg: float = 0.0  # the orientation errors' difference


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


_UNREAD = re.compile(r"payload: (\d+) bytes, at most \d+ accepted")


def refused_unread(payload: bytes, result: dict[str, Any]) -> int | None:
    """The size of a request refused before it was read (a query over the size limit: recorded with its size, not
    its bytes), else ``None``."""
    match = _UNREAD.fullmatch(str(result.get("message"))) if result.get("status") == "rejected" else None
    return int(match.group(1)) if match and not payload else None


def replay_request(req: Request, solver: PolicySolver, workspace: Workspace, tol: ReplayTolerance) -> Replayed:
    rid = req.result.get("id") if req.result else None
    base = Replayed(req.file, req.sequence, req.instrument, rid, "")
    if req.dropped is not None and req.result is None:
        base.verdict, base.detail = "dropped", "dropped by conflation when recorded"
        return base
    if req.payload is None or req.result is None:
        base.verdict, base.detail = "incomplete", "request or result missing (recording cut short?)"
        return base
    old = req.result
    size = refused_unread(req.payload, old)
    if size is not None:  # nothing to decode again: the refusal by size, at today's limit
        now = f"payload: {size} bytes, at most {MAX_PAYLOAD_BYTES} accepted" if size > MAX_PAYLOAD_BYTES else None
        base.verdict = "identical" if now == old["message"] else "changed"
        if now != old["message"]:
            base.detail = (f"recorded refused unread at {size} bytes; now {now or 'within the size limit'} (its bytes "
                           "were not kept: nothing else to compare)")
        return base
    try:
        request = decode_target(req.payload, solver.instrument, workspace, req.encoding, solver.goals)
    except WireError as err:
        if old["status"] != "rejected":
            base.verdict, base.detail = "changed", f"now rejected ({err}); recorded {old['status']}"
        elif old["message"] != str(err):
            base.verdict = "changed"
            base.detail = f"rejected for another reason: now {err!s}; recorded {old['message']}"
        else:
            base.verdict = "identical"
        return base
    if old["status"] == "rejected":
        base.verdict, base.detail = "changed", f"now accepted; recorded rejected ({old['message']})"
        return base
    if req.start is None:
        base.verdict, base.detail = "incomplete", "no start record"
        return base
    q_start = np.array(req.start["q_start"], dtype=np.float64)
    t = req.start["tolerance"]
    r = solver.solve(request.target2base, q_start, tolerance=Tolerance(t["position_mm"], t["orientation_deg"]),
                     goal=request.goal, max_steps=req.start.get("max_steps"),  # a deadline's cut, as recorded
                     prefer=req.start.get("prefer", "any"))  # a recording from before preferences: none
    old_q = np.array(old["q"], dtype=np.float64)
    dq = float(np.max(np.abs(r.q - old_q)))
    dpos = abs(r.position_error_mm - _num(old["position_error_mm"]))
    # a position goal's result reports no orientation error: there is none to compare
    drot = 0.0 if request.goal == "position" else abs(r.orientation_error_deg - _num(old["orientation_error_deg"]))
    dsteps = r.steps - int(old["steps"])
    if r.status == old["status"] and dq == 0.0 and dpos == 0.0 and drot == 0.0 and dsteps == 0:
        base.verdict = "identical"
        return base
    differences = []
    if r.status != old["status"]:
        differences.append(f"status {old['status']} → {r.status}")
    if dq > 0:
        differences.append(f"max Δq {dq:.3g}")
    if dpos > 0 or drot > 0:
        differences.append(f"Δerror {dpos:.3g} mm, {drot:.3g}°")
    if dsteps:
        differences.append(f"steps {old['steps']} → {r.steps}")
    within = (r.status == old["status"] and dq <= tol.q and dpos <= tol.position_mm
              and drot <= tol.orientation_deg and abs(dsteps) <= tol.steps)
    base.verdict, base.detail = ("within" if within else "changed"), "; ".join(differences)
    base.dq, base.dposition_mm, base.dorientation_deg = dq, dpos, drot
    return base


def check_request(req: Request, instrument: Instrument, workspace: Workspace,
                  formulation: Formulation | None) -> list[str]:
    """Problems with what the recording claims for one request (empty: consistent)."""
    problems: list[str] = []
    res = req.result
    if res is None:
        return problems
    qs = [np.array(c["q"], dtype=np.float64) for c in req.commands]
    for c, q in zip(req.commands, qs, strict=True):
        if not (np.all(np.isfinite(q)) and instrument.within_limits(q)):
            problems.append(f"command step {c['step']}: q {q.tolist()} non-finite or outside the limits")
    if res["status"] in ("rejected", "failed") or (res["status"] in ("unreachable", "timed_out")
                                                   and not res.get("commanded")):
        if req.commands:
            problems.append(f"{len(req.commands)} joint commands for a {res['status']} request that must not move")
        return problems
    if req.payload is None:
        return problems
    try:
        request = decode_target(req.payload, instrument, workspace, req.encoding)
    except WireError as err:
        return [f"recorded as {res['status']} but the recorded request is invalid: {err}"]
    q = np.array(res["q"], dtype=np.float64)
    if not (np.all(np.isfinite(q)) and instrument.within_limits(q)):
        problems.append(f"result q {q.tolist()} non-finite or outside the limits")
        return problems
    T = instrument.fk(q)
    pos = float(position_error_mm(T, request.target2base))
    oriented = request.goal != "position"  # a position goal reports no orientation figures
    rot = float(orientation_error_deg(T, request.target2base)) if oriented else 0.0
    if abs(pos - res["position_error_mm"]) > 1e-9 or (oriented and abs(rot - res["orientation_error_deg"]) > 1e-9):
        problems.append(f"reported errors {res['position_error_mm']:.6g} mm, {res['orientation_error_deg']}° "
                        f"but q gives {pos:.6g} mm, {rot:.6g}°")
    if oriented and res.get("pointing_error_deg") is not None:
        parts = orientation_parts_deg(T, request.target2base)
        said = (res["pointing_error_deg"], res["roll_error_deg"])
        if max(abs(a - b) for a, b in zip(parts, said, strict=True)) > 1e-9:
            problems.append(f"reported pointing and roll {said[0]:.6g}°, {said[1]:.6g}° but q gives "
                            f"{parts[0]:.6g}°, {parts[1]:.6g}°")
    if req.start is not None and res.get("prefer", "any") != req.start.get("prefer", "any"):
        problems.append(f"the result says prefer {res.get('prefer')!r}, the start record {req.start.get('prefer')!r}")
    if res.get("goal", "pose") != request.goal:
        problems.append(f"the result says goal {res.get('goal')!r}, the request asks {request.goal!r}")
    if res["status"] == "reached" and req.start is not None:
        t = req.start["tolerance"]
        if not goal_met(request.goal, pos, rot, t["position_mm"], t["orientation_deg"]):
            problems.append(f"reached but {pos:.3g} mm, {rot:.3g}° exceed the tolerance {t}")
    if res.get("commanded"):
        if not req.commands:
            problems.append("result says commanded, no joint command recorded")
        elif not np.array_equal(qs[-1], q) or not req.commands[-1]["final"]:
            problems.append("the last joint command is not the result's q marked final")
    if formulation is not None and len(qs) > 1:
        eps = step_sizes(formulation, instrument)
        jumps = np.abs(np.diff(np.array(qs), axis=0)) - eps
        if np.any(jumps > 1e-9):
            k = int(np.argwhere(jumps > 1e-9)[0][0])
            problems.append(f"path step {req.commands[k + 1]['step']} moves more than the step size {eps.tolist()}")
    return problems


@dataclass
class Report:
    """What a replay found. :param files: per file: name, requests, refused joint states, truncated, model.
    :param outcomes: one per request (refused joint states are no request: counted in ``files``, not here)."""

    files: list[dict[str, Any]]
    outcomes: list[Replayed]
    check_problems: list[dict[str, Any]]
    mode: str
    instruments: list[str] = field(default_factory=list)  # which description replayed each instrument

    @property
    def joint_states(self) -> int:
        """Refused joint states in all files: recorded with their reason, nothing to replay."""
        return sum(f.get("joint_states", 0) for f in self.files)

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {"requests": len(self.outcomes)}
        for o in self.outcomes:
            out[o.verdict] = out.get(o.verdict, 0) + 1
        if self.joint_states:
            out["refused_joint_states"] = self.joint_states
        return out

    @property
    def regression(self) -> bool:
        return any(o.verdict == "changed" for o in self.outcomes) or bool(self.check_problems)

    def to_json(self) -> dict[str, Any]:
        return {"mode": self.mode, "files": self.files, "instruments": self.instruments, "summary": self.counts(),
                "outcomes": [asdict(o) for o in self.outcomes], "check_problems": self.check_problems}

    def text(self) -> str:
        """The report as printed: per file its counts, a table of the real differences (``changed`` only: a
        difference within the tolerances is summed up in the summary), the check's problems, the summary."""
        lines = []
        for f in self.files:
            note = " (cut short: replayed up to its last complete chunk)" if f["truncated"] else ""
            states = _joint_states(f.get("joint_states", 0))
            lines.append(f"{f['file']}: {f['requests']} requests{', ' + states if states else ''}, "
                         f"recorded with {f['model']}{note}")
        lines += [f"instrument {n}" for n in self.instruments]
        changed = [o for o in self.outcomes if o.verdict == "changed"]
        if changed:
            lines += ["", "| file | seq | instrument | id | verdict | how |", "|---|---|---|---|---|---|"]
            lines += [f"| {o.file} | {o.sequence} | {o.instrument} | {o.id} | {o.verdict} | {o.detail} |"
                      for o in changed]
        if self.check_problems:
            lines += ["", "| file | seq | id | problem |", "|---|---|---|---|"]
            lines += [f"| {p['file']} | {p['sequence']} | {p['id']} | {p['problem']} |" for p in self.check_problems]
        c = self.counts()
        keys = ("identical", "within", "changed", "dropped", "incomplete")
        summary = ", ".join(f"{c.get(k, 0)} {k}" + (self._within() if k == "within" else "") for k in keys)
        states = _joint_states(self.joint_states)
        if self.mode == "check":
            summary = f"{len(self.check_problems)} problems in {c['requests']} requests"
        lines += ["", f"{self.mode}: {c['requests']} requests: {summary}"
                  + (f"; besides, {states} (recorded with the reason; not a request: nothing to replay)"
                     if states else ""),
                  "REGRESSION" if self.regression else "OK: everything matches"]
        return "\n".join(lines) + "\n"

    def _within(self) -> str:
        within = [o for o in self.outcomes if o.verdict == "within"]
        if not within:
            return " tolerance"
        return (f" tolerance (largest differences: Δq {max(o.dq for o in within):.2g}, Δerror "
                f"{max(o.dposition_mm for o in within):.2g} mm and {max(o.dorientation_deg for o in within):.2g}°)")


def _joint_states(n: int) -> str:
    return f"{n} refused joint state{'s' if n != 1 else ''}" if n else ""


def _formulation(meta: dict[str, dict[str, str]], instrument: str) -> Formulation | None:
    text = meta.get("endo_ik", {}).get(f"formulation.{instrument}")
    return Formulation.from_json(text) if text else None


def _restarts(meta: dict[str, dict[str, str]], instrument: str) -> int | None:
    """The best effort's restarts the recording served ``instrument`` with (its recorded formulation's; ``None``: it
    does not say, the model's)."""
    formulation = _formulation(meta, instrument)
    return formulation.restarts if formulation is not None else None


def recorded_description(meta: dict[str, dict[str, str]], instrument: str) -> InstrumentDescription | None:
    """The description the recording says instrument ``instrument`` was served with (``None``: it does not say)."""
    endo = meta.get("endo_ik", {})
    text = endo.get(f"instrument_description.{instrument}") or endo.get("instrument_description")
    return parse_description(json.loads(text)) if text else None


class ReplaySolvers:
    """Which instrument and solver replay an instrument's requests: the description given, else the recorded
    one (else Table I); the model given for that instrument (or for all), else the shipped model whose family
    covers the description, else the first that the measurement accepts (:func:`accept`, as serve chooses); the
    goal models given (for the goals below a pose), else the shipped ones whose family covers it. Each choice is
    said once per instrument (:attr:`notes`); a recorded acceptance by measurement is measured again and compared
    (:meth:`acceptance_problem`).

    :raises ModelMismatchError: (from :meth:`solver`) when no model can serve the description.
    """

    def __init__(self, instrument: Instrument | None = None, models: dict[str | None, Path] | None = None,
                 goal_models: list[Path] | None = None) -> None:
        self.given, self.models, self.goal_models = instrument, models or {}, goal_models
        self.notes: dict[str, str] = {}
        self._accepted: dict[tuple[str, str | None, int | None], Acceptance] = {}

    def instrument(self, meta: dict[str, dict[str, str]], name: str) -> Instrument:
        if self.given is not None:
            self.notes.setdefault(name, f"{name}: the given description {self.given.description.name!r}")
            return self.given
        recorded = recorded_description(meta, name)
        if recorded is None:
            self.notes.setdefault(name, f"{name}: no recorded description, Table I's")
            return Instrument.default()
        self.notes.setdefault(name, f"{name}: the recorded description {recorded.name!r} "
                                    f"(sha256 {recorded.sha256[:12]}…)")
        return Instrument(recorded)

    def solver(self, meta: dict[str, dict[str, str]], name: str) -> PolicySolver:
        instrument = self.instrument(meta, name)
        model = self.models.get(name, self.models.get(None))
        return self._acceptance(instrument, model, _restarts(meta, name)).solver

    def _acceptance(self, instrument: Instrument, model: Path | None, restarts: int | None) -> Acceptance:
        key = (instrument.description.sha256, str(model) if model else None, restarts)
        if key not in self._accepted:
            self._accepted[key] = accept(instrument, model, goal_models=self.goal_models, restarts=restarts)
        return self._accepted[key]

    def acceptance_problem(self, meta: dict[str, dict[str, str]], name: str) -> str | None:
        """What differs between the recording's acceptance of instrument ``name`` (``acceptance.<name>``: by its
        family, or by measurement and the figure) and today's (the same model measured again from the same draw);
        ``None`` when they agree or the recording says none. The result is said in :attr:`notes`."""
        text = meta.get("endo_ik", {}).get(f"acceptance.{name}")
        if not text:
            return None
        recorded = json.loads(text)
        instrument = self.instrument(meta, name)
        now = self._acceptance(instrument, self.models.get(name, self.models.get(None)), _restarts(meta, name))
        model = meta.get("endo_ik", {}).get(f"model.{name}")
        if model != now.solver.model_id:
            self.notes[f"{name}.acceptance"] = (f"{name}: accepted with {model} when recorded, "
                                                f"replayed with {now.solver.model_id}: acceptance not compared")
            return None
        if recorded.get("by") != now.by:
            return f"acceptance of {name}: by {recorded.get('by')} when recorded, by {now.by} now"
        if now.measurement is None:  # by its family, as recorded: nothing to say
            return None
        then = Measurement.from_dict(recorded["measurement"])
        if not same_figure(then, now.measurement):
            return (f"acceptance of {name}: measured {then.figure()} when recorded, {now.measurement.figure()} "
                    "now")
        self.notes[f"{name}.acceptance"] = (f"{name}: measured again, the recorded figure: "
                                            f"{now.measurement.figure()}")
        return None


def replay(paths: Iterable[Path], solver: PolicySolver | ReplaySolvers | None, tolerance: ReplayTolerance,
           check: bool, progress: bool = False) -> Report:
    """Replay (``solver`` given: one solver for every request, or :class:`ReplaySolvers` choosing per instrument)
    or check (``check``: against each instrument's recorded description) every request of every recording.

    :raises UnreadableRecording: when a file cannot be read at all.
    :raises ModelMismatchError: when a model cannot serve a recorded description.
    """
    from tqdm import tqdm

    recordings = [read_recording(Path(p)) for p in paths]
    chooser = solver if isinstance(solver, ReplaySolvers) else ReplaySolvers(
        solver.instrument if solver is not None else None)
    outcomes: list[Replayed] = []
    problems: list[dict[str, Any]] = []
    files = []
    workspaces: dict[str, Workspace] = {}
    per_instrument: dict[tuple[Path, str], tuple[PolicySolver | None, Instrument, Workspace, Formulation | None]] = {}
    total = sum(len(r.requests) for r in recordings)
    with tqdm(total=total, desc="replay", unit="req", disable=not progress) as bar:
        for rec in recordings:
            models = sorted({v for k, v in rec.metadata.get("endo_ik", {}).items() if k.startswith("model.")})
            states = sum(is_joint_state(r) for r in rec.requests)
            files.append({"file": rec.path.name, "requests": len(rec.requests) - states, "joint_states": states,
                          "truncated": rec.truncated, "model": ", ".join(models) or "unknown model"})
            for req in rec.requests:
                bar.update(1)
                if is_joint_state(req):
                    continue  # counted in its file's line and the summary
                # what a request is checked or replayed with, chosen once per file and instrument: the
                # description's parse, its workspace (a forward kinematics of 20,000 samples) and the recorded
                # formulation cost far more than one request's check
                chosen = per_instrument.get((rec.path, req.instrument))
                if chosen is None:
                    active = None if check else (
                        solver if isinstance(solver, PolicySolver) else chooser.solver(rec.metadata, req.instrument))
                    changed = None if check or isinstance(solver, PolicySolver) else chooser.acceptance_problem(
                        rec.metadata, req.instrument)
                    if changed is not None:
                        problems.append({"file": rec.path.name, "sequence": None, "id": None, "problem": changed})
                    instrument = active.instrument if active is not None else chooser.instrument(rec.metadata,
                                                                                                 req.instrument)
                    sha = instrument.description.sha256
                    if sha not in workspaces:
                        workspaces[sha] = Workspace.of(instrument)
                    chosen = per_instrument[(rec.path, req.instrument)] = (
                        active, instrument, workspaces[sha], _formulation(rec.metadata, req.instrument))
                active, instrument, workspace, formulation = chosen
                if check:
                    rid = req.result.get("id") if req.result else None
                    for p in check_request(req, instrument, workspace, formulation):
                        problems.append({"file": req.file, "sequence": req.sequence, "id": rid, "problem": p})
                    outcomes.append(Replayed(req.file, req.sequence, req.instrument, rid, "checked"))
                else:
                    assert active is not None
                    outcomes.append(replay_request(req, active, workspace, tolerance))
    return Report(files, outcomes, problems, "check" if check else "replay", list(chooser.notes.values()))


def write_json(report: Report, path: Path) -> None:
    path.write_text(json.dumps(report.to_json(), indent=2, default=str) + "\n")
