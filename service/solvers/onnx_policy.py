"""The exported policy: an ONNX actor run with onnxruntime, and the metadata that says what it serves.

This is the only module that runs onnxruntime's Python binding (:mod:`service.solvers.ort_native` runs its C
library, beside it, from the fused loop). The model carries (``metadata_props``):

- ``endo_ik.family``: the instruments it serves (:class:`service.core.family.InstrumentFamily`, JSON): the
  structure and a range for every parameter, those it was trained over; for the model shared across joints a
  :class:`service.core.family.StructureFamily` (joint counts, ranges, and the family it also trained on);
- ``endo_ik.instrument_sha256`` and ``endo_ik.instrument``: the family's nominal description (a model
  made before families existed has only these, and serves that description alone);
- ``endo_ik.formulation_version`` and ``endo_ik.formulation``: the observation and step (JSON);
- ``endo_ik.train_config``, ``endo_ik.timesteps``, ``endo_ik.curriculum_switches``: how it was trained.

The loader refuses a model for a description outside its family (naming the parameter, its value and
the model's range) or with another formulation version.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime as ort

from service.core.description import parse_description
from service.core.family import Family, FamilyError, InstrumentFamily, StructureFamily, family_from_json
from service.core.formulation import FORMULATION_VERSION, Formulation
from service.core.kinematics import Array, Instrument

METADATA_KEYS = ("endo_ik.instrument_sha256", "endo_ik.formulation_version", "endo_ik.formulation")
SHIPPED_MODEL = "policy.onnx"


class ModelMismatchError(ValueError):
    """The model was made for another instrument or another observation/step definition.

    :ivar parameter: the description's parameter outside the model's family (``joints[2].a``, ``structure``),
        or ``None`` when the mismatch is not the instrument's.
    :ivar reason: why the family refuses it, without the model's name or the advice (the family's own words), or
        ``None`` when the mismatch is not the family's.
    """

    def __init__(self, message: str, parameter: str | None = None, reason: str | None = None) -> None:
        super().__init__(message)
        self.parameter, self.reason = parameter, reason


class UnreadableModel(ValueError):
    """The file is not a model onnxruntime can load (not ONNX, a broken graph)."""


def shipped_model_path() -> Path:
    return Path(str(resources.files("service").joinpath("data").joinpath(SHIPPED_MODEL)))


def shipped_models() -> list[Path]:
    """The models shipped with the package, Table I's first."""
    first = shipped_model_path()
    return [first, *sorted(p for p in first.parent.glob("*.onnx") if p != first)]


def _session(data: bytes, where: str) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    try:
        return ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own bare exception types for what it cannot load
        raise UnreadableModel(f"{where}: onnxruntime cannot load it ({type(err).__name__}: {err})") from None


def model_info(path: Path) -> ModelInfo:
    """What the model at ``path`` says about itself (its metadata), without checking it against an instrument.

    :raises UnreadableModel: when onnxruntime cannot load it, or it is not an endo-ik policy.
    """
    data = Path(path).read_bytes()
    metadata = dict(_session(data, str(path)).get_modelmeta().custom_metadata_map)
    if not ("endo_ik.family" in metadata or "endo_ik.instrument" in metadata):
        raise UnreadableModel(f"{path}: not an endo-ik policy (no endo_ik.family in its metadata)")
    return ModelInfo(hashlib.sha256(data).hexdigest(), metadata)


def model_for(instrument: Instrument) -> Path:
    """The shipped pose model to serve ``instrument`` with: the first whose family covers it, else Table I's
    (which then says why it cannot)."""
    return next(iter(_shipped_covering(instrument, pose=True)), shipped_model_path())


def goal_models_for(instrument: Instrument) -> list[Path]:
    """The shipped models for the goals below a pose (:mod:`service.core.goals`) whose family covers
    ``instrument``; none for an instrument no such model covers (its position goals are then refused)."""
    return _shipped_covering(instrument, pose=False)


def _shipped_covering(instrument: Instrument, pose: bool) -> list[Path]:
    """The shipped models whose family covers ``instrument`` and that solve pose goals (``pose``) or not: a model of
    the instrument's own structure before the model shared across structures (:class:`StructureFamily`)."""
    covering = [(path, info) for path, info in _shipped_infos()
                if ("pose" in info.goals) == pose and info.family.contains(instrument.description)]
    return [path for path, info in sorted(covering, key=lambda c: isinstance(c[1].family, StructureFamily))]


@functools.cache
def _shipped_infos() -> tuple[tuple[Path, ModelInfo], ...]:
    """Every shipped model with what it says of itself, read once per process (the package's files)."""
    return tuple((path, model_info(path)) for path in shipped_models())


@dataclass(frozen=True)
class ModelInfo:
    """What a loaded model says about itself.

    :param sha256: hash of the ONNX file's bytes (the model id in results and recordings).
    :param metadata: every ``metadata_props`` entry.
    """

    sha256: str
    metadata: dict[str, str]

    @property
    def model_id(self) -> str:
        return f"policy-{self.sha256[:12]}"

    @property
    def goals(self) -> tuple[str, ...]:
        """The goals the model solves (:mod:`service.core.goals`): its metadata ``endo_ik.goals``, else those of its
        formulation's goal (a model made before goals existed: ``pose``)."""
        if "endo_ik.goals" in self.metadata:
            return tuple(json.loads(self.metadata["endo_ik.goals"]))
        return Formulation.from_json(self.metadata["endo_ik.formulation"]).goals

    @property
    def family(self) -> Family:
        """The instruments the model serves: its family (of one structure, or of many for a model shared across
        joints), or (an older model) its one description."""
        if "endo_ik.family" in self.metadata:
            return family_from_json(self.metadata["endo_ik.family"])
        return InstrumentFamily.exact(parse_description(json.loads(self.metadata["endo_ik.instrument"])))


def _check_serves(info: ModelInfo, instrument: Instrument, where: str) -> None:
    """Refuse ``instrument`` unless the model's family (or, for an older model, its one description) holds it.

    :raises ModelMismatchError: naming the parameter outside the family and the model's range for it.
    """
    metadata = info.metadata
    if "endo_ik.family" in metadata or "endo_ik.instrument" in metadata:
        family = info.family
        try:
            family.check(instrument.description)
        except FamilyError as err:
            raise ModelMismatchError(
                f"{where}: cannot serve {instrument.description.name!r}: {err}; the model serves the family "
                f"around {family.nominal.name!r} (`endo-ik model-info {where}` lists it); for another "
                "instrument, train a model: endo-ik train --instrument FILE", err.parameter, str(err)) from None
    elif metadata["endo_ik.instrument_sha256"] != instrument.description.sha256:
        raise ModelMismatchError(
            f"{where}: trained for instrument {metadata['endo_ik.instrument_sha256'][:12]}…, asked to serve "
            f"{instrument.description.name!r} ({instrument.description.sha256[:12]}…); retrain or pass its "
            "description", "sha256")


class OnnxPolicy:
    """``policy(obs (N, D) float32) -> actions (N, J or J + 1) float64`` on one CPU thread.

    :ivar data: the model's bytes (the fused loop's C API session is made from them).
    """

    def __init__(self, session: ort.InferenceSession, info: ModelInfo, formulation: Formulation,
                 data: bytes | None = None) -> None:
        self.session, self.info, self.formulation, self.data = session, info, formulation, data
        self._input = session.get_inputs()[0].name
        self._output = session.get_outputs()[0].name
        self._one_row = session.get_inputs()[0].shape[0] == 1  # a shared model's graph (training/shared.py)

    @classmethod
    def load(cls, path: str | Path | None, instrument: Instrument, check_family: bool = True) -> OnnxPolicy:
        """Load a model file (``None``: the shipped one for ``instrument``, :func:`model_for`) for ``instrument``.

        :raises ModelMismatchError: when the model was made for another instrument or formulation.
        :raises UnreadableModel: when onnxruntime cannot load the file.
        :raises FileNotFoundError: when the file does not exist.

        ``check_family=False`` serves an instrument outside the model's family (its structure must still fit):
        for studies of how far a model carries (``experiments/family_sweep.py``), never for the service.
        """
        p = Path(path) if path is not None else model_for(instrument)
        if not p.is_file():
            raise FileNotFoundError(f"model: no such file {p}")
        return cls.from_bytes(p.read_bytes(), instrument, str(p), check_family)

    @classmethod
    def from_bytes(cls, data: bytes, instrument: Instrument, where: str = "model",
                   check_family: bool = True) -> OnnxPolicy:
        session = _session(data, where)
        metadata = dict(session.get_modelmeta().custom_metadata_map)
        missing = [k for k in METADATA_KEYS if k not in metadata]
        if missing:
            raise ModelMismatchError(f"{where}: not an endo-ik policy, metadata lacks {missing}")
        info = ModelInfo(hashlib.sha256(data).hexdigest(), metadata)
        if check_family:
            _check_serves(info, instrument, where)
        if metadata["endo_ik.formulation_version"] != FORMULATION_VERSION:
            raise ModelMismatchError(
                f"{where}: observation/step version {metadata['endo_ik.formulation_version']!r}, "
                f"this service implements {FORMULATION_VERSION!r}"
            )
        formulation = Formulation.from_json(metadata["endo_ik.formulation"])
        dim = session.get_inputs()[0].shape[-1]
        if formulation.observation == "joints" and not isinstance(dim, int):  # a dynamic axis: any joint count
            dim = formulation.observation_width(instrument)
        if dim != formulation.observation_width(instrument):
            raise ModelMismatchError(
                f"{where}: input width {dim}, formulation needs {formulation.observation_width(instrument)}")
        width = session.get_outputs()[0].shape[-1]
        if formulation.observation == "joints" and not isinstance(width, int):
            width = formulation.action_size(instrument)
        if width != formulation.action_size(instrument):
            raise ModelMismatchError(f"{where}: output width {width}, formulation needs "
                                     f"{formulation.action_size(instrument)}")
        return cls(session, info, formulation, data)

    def __call__(self, observation: np.ndarray) -> Array:
        if self._one_row and len(observation) > 1:  # a graph that takes one observation at a time: row by row
            return np.concatenate([self(row[None]) for row in observation])
        out = self.session.run([self._output], {self._input: observation})[0]
        return np.asarray(out, dtype=np.float64)
