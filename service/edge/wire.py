"""The wire codec: msgpack payloads in and out, validated against ``schemas/`` and the rules no schema says.

Decoding is the edge where bad input stops: :func:`decode_target` turns raw bytes into a frozen
:class:`TargetRequest` or raises :class:`WireError` naming the field, what was received and what was
expected. Nothing past this module re-checks what it let through. Encoding, the other half: every map
the service sends or records (IKResult, JointCommand, the records) is built by :mod:`service.edge.messages`
on :func:`pack`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import fastjsonschema
import msgpack
import numpy as np
from jsonschema import Draft202012Validator

from service.core.kinematics import Array, FieldError, Instrument, check_finite_array, check_transform
from service.core.rotations import matrix_from_quaternion

ENCODING = "application/msgpack"
MAX_PAYLOAD_BYTES = 16 * 1024
QUATERNION_NORM_TOL = 1e-6
ROTATION_TOL = 1e-6
SCHEMA_NAMES = (
    "target_pose", "joint_command", "ik_result", "joint_state", "record_start", "record_rejected", "record_dropped",
)


class WireError(FieldError):
    """A payload that cannot be served; ``str()`` is ``"<field>: <problem>"``, the text results and records carry.

    :param field: the offending field (``payload`` for the whole message, ``seed[2]`` for one element).
    :param problem: what is wrong, with what was received and what was expected.
    """


@cache
def schema(name: str) -> dict[str, Any]:
    """The JSON Schema ``schemas/<name>.schema.json`` (the wire contract)."""
    if name not in SCHEMA_NAMES:
        raise ValueError(f"schema: expected one of {SCHEMA_NAMES}, got {name!r}")
    text = resources.files("schemas").joinpath(f"{name}.schema.json").read_text()
    loaded: dict[str, Any] = json.loads(text)
    return loaded


@cache
def validator(name: str) -> Draft202012Validator:
    return Draft202012Validator(schema(name))


@cache
def fast_validator(name: str) -> Callable[[Any], Any]:
    """The schema compiled to Python by fastjsonschema: ~10 µs a message instead of ~70 (the hot path)."""
    compiled: Callable[[Any], Any] = fastjsonschema.compile(schema(name))
    return compiled


def _field_path(path: Any) -> str:
    parts = [f"[{p}]" if isinstance(p, int) else f".{p}" for p in path]
    return ("".join(parts).lstrip(".")) or "payload"


def check_schema(name: str, message: Any) -> None:
    """Validate ``message`` against schema ``name``.

    A valid message passes the compiled validator alone; an invalid one is explained by jsonschema,
    whose messages name the field and the rule.

    :raises WireError: for the first (deepest-path) violation, naming its field.
    """
    try:
        fast_validator(name)(message)
        return
    except fastjsonschema.JsonSchemaException as fast_error:
        errors = sorted(validator(name).iter_errors(message), key=lambda e: (-len(e.absolute_path), e.message))
        if not errors:  # the two validators disagree: refuse all the same, with the compiled one's reason
            raise WireError("payload", str(fast_error)) from None
    err = errors[0]
    text = err.message if len(err.message) <= 200 else err.message[:200] + "…"
    raise WireError(_field_path(err.absolute_path), text)


def unpack(payload: bytes, what: str = "payload") -> Any:
    """msgpack bytes to Python objects, bounded in size.

    :raises WireError: when too large, not msgpack, or trailing bytes follow the message.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(what, f"{len(payload)} bytes, at most {MAX_PAYLOAD_BYTES} accepted")
    try:
        return msgpack.unpackb(
            payload, raw=False, strict_map_key=True, max_str_len=4096, max_bin_len=4096, max_array_len=64,
            max_map_len=64, max_ext_len=0,
        )
    except msgpack.ExtraData:
        raise WireError(what, "trailing bytes after the msgpack message") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise WireError(what, f"not a valid msgpack message ({type(exc).__name__}: {exc})") from None


def _finite(values: Any, field: str) -> Array:
    """``values`` (a list the schema has shaped) as an array, all finite: the kinematics' own check."""
    with _as_wire_error():
        return check_finite_array(values, field, np.shape(values), batch=False)


@contextmanager
def _as_wire_error() -> Iterator[None]:
    """A kinematics check's :class:`FieldError` as a :class:`WireError` with the same field and problem."""
    try:
        yield
    except FieldError as err:
        raise WireError(err.field, err.problem) from None


@dataclass(frozen=True)
class RequestedTolerance:
    """A request's tolerance; a bound it leaves out is ``None`` (the model's applies)."""

    position_mm: float | None
    orientation_deg: float | None


@dataclass(frozen=True)
class TargetRequest:
    """A validated TargetPose.

    :param id: echoed back.
    :param target2base: ``(4, 4)`` target tip pose, mm.
    :param seed: ``(5,)`` start configuration, or ``None``.
    :param tolerance: requested tolerance (either bound may be left out), or ``None`` (the model's).
    :param allow_approximate: command the best effort of an unreachable target.
    :param stamp_ns: sender's time, or ``None``.
    """

    id: str | int
    target2base: Array
    seed: Array | None
    tolerance: RequestedTolerance | None
    allow_approximate: bool
    stamp_ns: int | None


def request_id_of(message: Any) -> str | int | None:
    """The id of a (possibly invalid) message, if it has a usable one: rejections echo it."""
    if isinstance(message, dict):
        rid = message.get("id")
        if isinstance(rid, str) and 0 < len(rid) <= 128:
            return rid
        if isinstance(rid, int) and not isinstance(rid, bool) and -(2**63) <= rid < 2**63:
            return rid
    return None


def decode_target(payload: bytes, instrument: Instrument, workspace: Workspace) -> TargetRequest:
    """Bytes of a TargetPose to a :class:`TargetRequest`.

    :raises WireError: naming the first problem: size, msgpack, schema, finiteness, quaternion norm,
        rotation properness, seed limits, workspace.
    """
    message = unpack(payload)
    check_schema("target_pose", message)
    # Finite but huge numbers (1e308) overflow in the norms below: the checks then refuse them, quietly.
    with np.errstate(over="ignore", invalid="ignore"):
        return _target_request(message, instrument, workspace)


def _target_request(message: dict[str, Any], instrument: Instrument, workspace: Workspace) -> TargetRequest:
    if "matrix" in message:
        with _as_wire_error():  # finite, orthonormal, determinant +1, last row 0 0 0 1
            T = check_transform(message["matrix"], "matrix", batch=False, atol=ROTATION_TOL)
    else:
        position = _finite(message["position"], "position")
        quat = _finite(message["orientation"], "orientation")
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > QUATERNION_NORM_TOL:
            raise WireError("orientation",
                            f"quaternion [qx, qy, qz, qw] has norm {norm:.9g}, expected 1 within {QUATERNION_NORM_TOL}")
        T = np.eye(4)
        T[:3, :3] = matrix_from_quaternion(quat / norm)
        T[:3, 3] = position
    outside = workspace.distance_outside_mm(T[:3, 3])
    if outside > workspace.margin_mm:
        raise WireError(
            "position" if "position" in message else "matrix",
            f"target at {np.round(T[:3, 3], 3).tolist()} mm lies {outside:.1f} mm outside the workspace "
            f"(x {workspace.bounds_text()}); at most {workspace.margin_mm:g} mm is accepted as a best-effort target",
        )
    seed = None
    if "seed" in message:
        seed = _finite(message["seed"], "seed")
        low = np.flatnonzero(seed < instrument.lower)
        high = np.flatnonzero(seed > instrument.upper)
        if low.size or high.size:
            j = int(low[0] if low.size else high[0])
            raise WireError(
                f"seed[{j}]", f"{seed[j]:g} outside the joint limits [{instrument.lower[j]:g}, {instrument.upper[j]:g}]"
            )
    tolerance = None
    if "tolerance" in message:
        tol = message["tolerance"]
        tolerance = RequestedTolerance(
            float(tol["position_mm"]) if "position_mm" in tol else None,
            float(tol["orientation_deg"]) if "orientation_deg" in tol else None,
        )
    stamp = message.get("stamp_ns")
    return TargetRequest(
        id=message["id"], target2base=T, seed=seed, tolerance=tolerance,
        allow_approximate=bool(message.get("allow_approximate", False)), stamp_ns=stamp,
    )


def decode_joint_state(payload: bytes, instrument: Instrument) -> Array:
    """Bytes of a JointState to q ``(5,)``, inside the limits within 1e-6 (then clamped onto them).

    :raises WireError: as :func:`decode_target`.
    """
    message = unpack(payload)
    check_schema("joint_state", message)
    q = _finite(message["q"], "q")
    if not instrument.within_limits(q, tolerance=1e-6):
        raise WireError("q", f"{q.tolist()} outside the joint limits")
    return instrument.clamp(q)


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box around every tip position inside the joint limits, mm, and a margin.

    Targets inside box + margin are served (unreachable ones as best effort); farther ones are refused.
    """

    lower_mm: Array
    upper_mm: Array
    margin_mm: float = 20.0

    @classmethod
    def of(cls, instrument: Instrument, margin_mm: float = 20.0, samples: int = 20_000) -> Workspace:
        rng = np.random.default_rng(0)
        q = instrument.random_q(rng, samples)
        corners = np.array(np.meshgrid(*zip(instrument.lower, instrument.upper, strict=True))).reshape(5, -1).T
        p = instrument.fk(np.concatenate([q, corners]))[:, :3, 3]
        return cls(p.min(axis=0), p.max(axis=0), margin_mm)

    def distance_outside_mm(self, position_mm: Array) -> float:
        gap = np.maximum(self.lower_mm - position_mm, 0.0) + np.maximum(position_mm - self.upper_mm, 0.0)
        return float(np.linalg.norm(gap))

    def bounds_text(self) -> str:
        lo, hi = np.round(self.lower_mm, 1), np.round(self.upper_mm, 1)
        return f"{lo[0]}…{hi[0]}, y {lo[1]}…{hi[1]}, z {lo[2]}…{hi[2]} mm"


def pack(message: Any) -> bytes:
    """A message to msgpack bytes (floats as float64)."""
    data: bytes = msgpack.packb(message, use_bin_type=True)
    return data


def floats(values: Array) -> list[float]:
    return [float(v) for v in np.asarray(values).ravel()]
