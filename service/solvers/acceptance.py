"""Which model serves an instrument: by its family where one covers it, else by measurement.

A family says where a model was trained, not where it works. A description that no candidate model's family covers
is **measured** before it is served: :data:`VALIDATION_TARGETS` reachable targets (its own forward kinematics of
joint vectors drawn uniformly inside its limits) from random starts, drawn from :data:`VALIDATION_SEED`, solved as
the service solves them (:meth:`PolicySolver.solve`: the loop, its restarts, the finish), each answer checked
against the numpy forward kinematics (:meth:`Instrument.fk`, not the compiled loop's) and every configuration of
its path checked inside the limits. It is served when every target is reached within the model's tolerance with
no joint outside its limits; with 3,000 targets and no miss the 95 % upper bound on the miss rate is 0.1 %
(Clopper-Pearson). Else it is refused with the figure and the worst targets, beside every other candidate's reason.

The measurement is a function of the model's bytes and the description alone (the same seed, the same targets,
a deterministic solve): two runs give one figure, and replay re-measures it from the recording's metadata
(:func:`same_figure`). ``strict`` (the instrument setting ``family_only``) serves families alone.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import beta

from service.core.kinematics import Instrument, orientation_error_deg, position_error_mm
from service.solvers.onnx_policy import ModelInfo, ModelMismatchError, model_info, shipped_model_path, shipped_models
from service.solvers.policy import PolicySolver
from service.solvers.polish import BEST_EFFORTS, PolishConfig

VALIDATION_TARGETS = 3000  # no miss in 3,000: the miss rate is below 0.1 % at 95 % confidence
VALIDATION_SEED = 0
WORST_KEPT = 5  # the worst targets a measurement keeps (for the refusal, the recording)
STOP_AFTER_MISSES = 25  # a model that has missed this many is refused: the rest would cost seconds to say no again
_SLACK = 1e-9  # relative: the loop's errors and numpy's may differ in the last bits


@dataclass(frozen=True)
class Miss:
    """One target the measurement missed (not reached, or a path outside the limits).

    :param index: which target (of the seeded draw): ``q_target`` and ``q_start`` can be drawn again from it.
    :param q_target: the joint vector whose forward kinematics is the target (mm, then rad).
    :param q_start: the start it was solved from.
    :param status: the solve's status.
    :param position_mm, orientation_deg: the answer's errors by the numpy forward kinematics.
    :param outside_limits: whether a configuration of its path lies outside the limits or is not finite.
    """

    index: int
    q_target: tuple[float, ...]
    q_start: tuple[float, ...]
    status: str
    position_mm: float
    orientation_deg: float
    outside_limits: bool


@dataclass(frozen=True)
class Measurement:
    """How a model solves an instrument outside its family: what :func:`measure` found.

    :param model_id: the model (``policy-<sha256[:12]>``); :param model_sha256: its file's sha256.
    :param description_sha256: the instrument description's; :param description_name: its name.
    :param targets: how many targets; :param seed: the draw's seed.
    :param solved: how many of them were solved (all, unless the measurement stopped after
        :data:`STOP_AFTER_MISSES` misses: the model is then refused on the first ``solved``).
    :param tolerance_mm, tolerance_deg: the model's tolerance the targets are judged by.
    :param reached: targets reached within it, by the numpy forward kinematics.
    :param outside_limits: answers with a configuration of their path outside the limits (or not finite).
    :param position_mm_max, orientation_deg_max: the largest errors of the reached answers.
    :param worst: up to :data:`WORST_KEPT` misses, the largest errors (relative to the tolerance) first.
    :param seconds: how long it took (not part of the figure).
    :param measured_at: when (UTC, ISO 8601; not part of the figure).
    """

    model_id: str
    model_sha256: str
    description_sha256: str
    description_name: str
    targets: int
    seed: int
    solved: int
    tolerance_mm: float
    tolerance_deg: float
    reached: int
    outside_limits: int
    position_mm_max: float
    orientation_deg_max: float
    worst: tuple[Miss, ...] = ()
    seconds: float = 0.0
    measured_at: str = ""

    @property
    def accepted(self) -> bool:
        """Served: every target reached, no path outside the limits."""
        return self.solved == self.targets and self.reached == self.targets and self.outside_limits == 0

    @property
    def miss_rate_upper(self) -> float:
        """The 95 % upper confidence bound on the miss rate (Clopper-Pearson), a fraction."""
        misses = self.solved - self.reached
        return 1.0 if misses >= self.solved else float(beta.ppf(0.95, misses + 1, self.solved - misses))

    def figure(self) -> str:
        """The figure, for people (degrees labelled)."""
        stopped = (f" (stopped after {self.solved - self.reached} misses, of {self.targets})"
                   if self.solved < self.targets else "")
        return (f"{self.reached}/{self.solved} reachable targets reached within {self.tolerance_mm:g} mm and "
                f"{self.tolerance_deg:g}°{stopped}, {self.outside_limits} outside the limits; miss rate below "
                f"{100 * self.miss_rate_upper:.2g} % at 95 % (seed {self.seed}, {self.seconds:.1f} s)")

    def worst_text(self) -> str:
        return "; ".join(f"target {m.index} ({m.status}, {m.position_mm:.3g} mm, {m.orientation_deg:.3g}°"
                         f"{', outside the limits' if m.outside_limits else ''})" for m in self.worst)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["accepted"] = self.accepted
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Measurement:
        raw = {k: v for k, v in raw.items() if k != "accepted"}
        worst = tuple(Miss(**{**m, "q_target": tuple(m["q_target"]), "q_start": tuple(m["q_start"])})
                      for m in raw.pop("worst", ()))
        return cls(**raw, worst=worst)


def same_figure(a: Measurement, b: Measurement) -> bool:
    """Whether two measurements found the same (everything but their time)."""
    da, db = a.to_dict(), b.to_dict()
    for d in (da, db):
        d.pop("seconds"), d.pop("measured_at")
    return bool(da == db)


def validation_draw(instrument: Instrument, targets: int = VALIDATION_TARGETS, seed: int = VALIDATION_SEED
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The measurement's joint vectors: ``(q_target (n, J), q_start (n, J))``, uniform inside the limits."""
    rng = np.random.default_rng(seed)
    return instrument.random_q(rng, targets), instrument.random_q(rng, targets)


def measure(solver: PolicySolver, targets: int = VALIDATION_TARGETS, seed: int = VALIDATION_SEED) -> Measurement:
    """Measure ``solver`` on its instrument (see the module docstring).

    :param solver: the policy as served (its loop, restarts and finish), loaded without its family check.
    """
    t0 = time.perf_counter()
    inst, tol = solver.instrument, solver.tolerance
    q_target, q_start = validation_draw(inst, targets, seed)
    poses = inst.fk(q_target)
    results, inside_list = [], []
    missed = 0  # as the loop judges (the numpy kinematics judges again below)
    for i in range(targets):
        if missed >= STOP_AFTER_MISSES:
            break
        r = solver.solve(poses[i], q_start[i])
        results.append(r)
        inside_list.append(_within(inst, r))
        missed += r.status != "reached" or not inside_list[-1]
    solved = len(results)
    tips = inst.fk(np.array([r.q for r in results]))
    pos = position_error_mm(tips, poses[:solved])
    rot = orientation_error_deg(tips, poses[:solved])
    inside = np.array(inside_list)
    ok = (np.array([r.status == "reached" for r in results]) & (pos <= tol.position_mm * (1 + _SLACK))
          & (rot <= tol.orientation_deg * (1 + _SLACK)))
    good = ok & inside
    reached, outside = int(np.sum(ok)), int(np.sum(~inside))
    pos_max = float(np.max(pos[good], initial=0.0))
    rot_max = float(np.max(rot[good], initial=0.0))
    misses = [(max(pos[i] / tol.position_mm, rot[i] / tol.orientation_deg) + (0.0 if inside[i] else 1e9),
               Miss(int(i), tuple(q_target[i].tolist()), tuple(q_start[i].tolist()), results[i].status, float(pos[i]),
                    float(rot[i]), not bool(inside[i])))
              for i in np.flatnonzero(~good)]
    misses.sort(key=lambda m: -m[0])
    info = getattr(solver.policy, "info", None)
    return Measurement(
        solver.model_id, info.sha256 if info is not None else "", inst.description.sha256, inst.description.name,
        targets, seed, solved, tol.position_mm, tol.orientation_deg, reached, outside, pos_max, rot_max,
        tuple(m for _, m in misses[:WORST_KEPT]), time.perf_counter() - t0,
        time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))


def _within(inst: Instrument, result: Any) -> bool:
    """Every configuration of the answer's path, and the answer, finite and inside the limits."""
    return bool(np.all(inst.within_limits(np.vstack([result.path, result.q]))))


@dataclass(frozen=True)
class Candidate:
    """What one model said of an instrument: its family's verdict, and the measurement where one was made.

    :param path: the model file; :param family: ``None`` where its family covers the instrument, else why not.
    :param measurement: the measurement (``None``: not measured); :param why_not_measured: the reason, where not.
    """

    path: Path
    family: str | None
    measurement: Measurement | None = None
    why_not_measured: str | None = None

    def text(self) -> str:
        if self.family is None:
            return f"{self.path.name}: its family covers it"
        out = f"{self.path.name}: outside its family ({self.family})"
        if self.measurement is not None:
            verdict = "served by measurement" if self.measurement.accepted else "measured and refused"
            out += f"; {verdict}: {self.measurement.figure()}"
            if self.measurement.worst:
                out += f"; worst: {self.measurement.worst_text()}"
        elif self.why_not_measured:
            out += f"; not measured: {self.why_not_measured}"
        return out


@dataclass(frozen=True)
class Acceptance:
    """The model chosen for an instrument and why.

    :param solver: the policy to serve; :param by: ``family`` or ``measurement``.
    :param candidates: every model considered, in order, with its verdict.
    """

    solver: PolicySolver
    by: str
    candidates: tuple[Candidate, ...]

    @property
    def measurement(self) -> Measurement | None:
        return next((c.measurement for c in self.candidates if c.measurement is not None
                     and c.measurement.accepted), None) if self.by == "measurement" else None

    def to_dict(self) -> dict[str, Any]:
        """What the recording's metadata and the status say: how it was accepted, and the measurement's figure."""
        out: dict[str, Any] = {"by": self.by}  # the model is named beside it (status, metadata model.<id>)
        m = self.measurement
        if m is not None:
            out["measurement"] = m.to_dict()
        return out


class NoModelServes(ModelMismatchError):
    """No candidate model serves the instrument: :attr:`candidates` says why each did not."""

    def __init__(self, message: str, candidates: tuple[Candidate, ...]) -> None:
        super().__init__(message, "structure")
        self.candidates = candidates


def _candidates(model: Path | None) -> list[Path]:
    """The models to try: the one given, else the shipped pose models (Table I's first, the shared one last)."""
    if model is not None:
        return [Path(model)]
    pose = [p for p in shipped_models() if "pose" in _info(p).goals]
    return sorted(pose, key=lambda p: (p != shipped_model_path(), _shared(p)))


@functools.cache
def _info(path: Path) -> ModelInfo:
    """What a model says of itself, read once per process (each read opens an onnxruntime session)."""
    return model_info(path)


def _shared(path: Path) -> bool:
    from service.core.family import StructureFamily

    return isinstance(_info(path).family, StructureFamily)


def _same_structure(path: Path, instrument: Instrument) -> bool:
    """Whether a model can be measured on ``instrument``: a shared model on any chain; a model of one structure
    on a chain of its joint types."""
    from service.core.family import InstrumentFamily

    family = _info(path).family
    return not isinstance(family, InstrumentFamily) or family.structure == tuple(instrument.joint_types)


def accept(instrument: Instrument, model: Path | None = None, strict: bool = False,
           polish: PolishConfig | None = BEST_EFFORTS, goal_models: Sequence[str | Path] | None = None,
           targets: int = VALIDATION_TARGETS, seed: int = VALIDATION_SEED, restarts: int | None = None
           ) -> Acceptance:
    """The model to serve ``instrument`` with: the first candidate (``model``, else the shipped pose models) whose
    family covers it; else (unless ``strict``) the first that the measurement accepts, of those of its structure
    (a shared model: any). ``restarts``: a best effort's restarts in place of each model's (the instrument setting;
    the measurement is of the model as it will be served).

    :raises NoModelServes: naming every candidate and why it did not serve (its family's reason, the
        measurement's figure and worst targets), in one message.
    :raises UnreadableModel, FileNotFoundError: for a model that cannot be read.
    """
    paths = _candidates(model)
    refused: list[tuple[Path, ModelMismatchError]] = []
    for path in paths:
        try:
            solver = PolicySolver.load(path, instrument, polish=polish, goal_models=goal_models, restarts=restarts)
        except ModelMismatchError as err:
            refused.append((path, err))
            continue
        return Acceptance(solver, "family", (*(Candidate(p, _family_reason(e)) for p, e in refused),
                                             Candidate(path, None)))
    candidates: list[Candidate] = []
    # a model shared across structures first: made for chains it has not seen (and its restarts)
    order = sorted(refused, key=lambda r: not _shared(r[0]))
    for k, (path, refusal) in enumerate(order):
        reason = _family_reason(refusal)
        if strict:
            candidates.append(Candidate(path, reason, why_not_measured="this instrument serves families only "
                                                                       "(family_only)"))
        elif refusal.parameter is None:  # another formulation: nothing to measure
            candidates.append(Candidate(path, reason, why_not_measured="it cannot run on this service"))
        elif not _same_structure(path, instrument):
            candidates.append(Candidate(path, reason, why_not_measured="a model of another structure"))
        else:
            try:
                solver = PolicySolver.load(path, instrument, polish=polish, goal_models=goal_models,
                                           check_family=False, restarts=restarts)
            except ModelMismatchError as load_err:
                candidates.append(Candidate(path, reason, why_not_measured=_family_reason(load_err)))
                continue
            m = measure(solver, targets, seed)
            candidates.append(Candidate(path, reason, m))
            if m.accepted:
                rest = (Candidate(p, _family_reason(e), why_not_measured="an earlier model was accepted")
                        for p, e in order[k + 1:])
                return Acceptance(solver, "measurement", (*candidates, *rest))
    lines = "\n".join(f"  - {c.text()}" for c in candidates)
    hint = ("serve it with a model of its own (endo-ik train --instrument FILE --export MODEL, then --model)"
            if not strict else "serve it without family_only to have it measured, or train a model of its own")
    raise NoModelServes(f"no model serves {instrument.description.name!r} "
                        f"(sha256 {instrument.description.sha256[:12]}…):\n{lines}\n  {hint}", tuple(candidates))


def _family_reason(err: ModelMismatchError) -> str:
    """A loader's refusal without its file name (the candidate's line names the file): the family's own words, else
    the message after the file."""
    return err.reason or str(err).partition(": ")[2] or str(err)
