"""The exported policy: an ONNX actor run with onnxruntime, and the metadata that says what it serves.

This is the only module that imports onnxruntime. The model carries (``metadata_props``):

- ``endo_ik.instrument_sha256``: the hash of the instrument description it was trained on;
- ``endo_ik.formulation_version`` and ``endo_ik.formulation``: the observation and step (JSON);
- ``endo_ik.train_config``, ``endo_ik.timesteps``, ``endo_ik.curriculum_switches``: how it was trained.

The loader refuses a model whose instrument hash or formulation version does not match.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime as ort

from service.core.formulation import FORMULATION_VERSION, Formulation
from service.core.kinematics import Array, Instrument

METADATA_KEYS = ("endo_ik.instrument_sha256", "endo_ik.formulation_version", "endo_ik.formulation")
SHIPPED_MODEL = "policy.onnx"


class ModelMismatchError(ValueError):
    """The model was made for another instrument or another observation/step definition."""


class UnreadableModel(ValueError):
    """The file is not a model onnxruntime can load (not ONNX, a broken graph)."""


def shipped_model_path() -> Path:
    return Path(str(resources.files("service").joinpath("data").joinpath(SHIPPED_MODEL)))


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


class OnnxPolicy:
    """``policy(obs (N, D) float32) -> actions (N, 5) float64`` on one CPU thread."""

    def __init__(self, session: ort.InferenceSession, info: ModelInfo, formulation: Formulation) -> None:
        self.session, self.info, self.formulation = session, info, formulation
        self._input = session.get_inputs()[0].name
        self._output = session.get_outputs()[0].name

    @classmethod
    def load(cls, path: str | Path | None, instrument: Instrument) -> OnnxPolicy:
        """Load a model file (``None``: the shipped one) for ``instrument``.

        :raises ModelMismatchError: when the model was made for another instrument or formulation.
        :raises UnreadableModel: when onnxruntime cannot load the file.
        :raises FileNotFoundError: when the file does not exist.
        """
        p = Path(path) if path is not None else shipped_model_path()
        if not p.is_file():
            raise FileNotFoundError(f"model: no such file {p}")
        return cls.from_bytes(p.read_bytes(), instrument, str(p))

    @classmethod
    def from_bytes(cls, data: bytes, instrument: Instrument, where: str = "model") -> OnnxPolicy:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            session = ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own bare exception types for what it cannot load
            raise UnreadableModel(f"{where}: onnxruntime cannot load it ({type(err).__name__}: {err})") from None
        metadata = dict(session.get_modelmeta().custom_metadata_map)
        missing = [k for k in METADATA_KEYS if k not in metadata]
        if missing:
            raise ModelMismatchError(f"{where}: not an endo-ik policy, metadata lacks {missing}")
        expected = instrument.description.sha256
        if metadata["endo_ik.instrument_sha256"] != expected:
            raise ModelMismatchError(
                f"{where}: trained for instrument {metadata['endo_ik.instrument_sha256'][:12]}…, "
                f"asked to serve {instrument.description.name!r} ({expected[:12]}…); retrain or pass its description"
            )
        if metadata["endo_ik.formulation_version"] != FORMULATION_VERSION:
            raise ModelMismatchError(
                f"{where}: observation/step version {metadata['endo_ik.formulation_version']!r}, "
                f"this service implements {FORMULATION_VERSION!r}"
            )
        formulation = Formulation.from_json(metadata["endo_ik.formulation"])
        dim = session.get_inputs()[0].shape[-1]
        if dim != formulation.observation_width(instrument):
            raise ModelMismatchError(
                f"{where}: input width {dim}, formulation needs {formulation.observation_width(instrument)}")
        width = session.get_outputs()[0].shape[-1]
        if width != formulation.action_size(instrument):
            raise ModelMismatchError(f"{where}: output width {width}, formulation needs "
                                     f"{formulation.action_size(instrument)}")
        return cls(session, ModelInfo(hashlib.sha256(data).hexdigest(), metadata), formulation)

    def __call__(self, observation: np.ndarray) -> Array:
        out = self.session.run([self._output], {self._input: observation})[0]
        return np.asarray(out, dtype=np.float64)
