"""The wire codec: msgpack or JSON payloads in, validated against ``schemas/`` and the rules no schema says.

Decoding is the edge where bad input stops: :func:`decode_target` turns raw bytes into a frozen
:class:`TargetRequest` or raises :class:`WireError` naming the field, what was received and what was
expected. Nothing past this module re-checks what it let through. Encoding, the other half: every map
the service sends or records (IKResult, JointCommand, the records) is built by :mod:`service.edge.messages`
on :func:`pack`; :func:`json_bytes` is the same map for a JSON client.

Two encodings, one contract (the schemas): a payload is read as msgpack or as JSON by :func:`wire_format`,
from the sample's Zenoh encoding when it names one (``application/msgpack``; ``application/json``,
``text/json``), else by content (``zenoh/bytes``, the default, ``text/plain`` and any other): UTF-8 text is
JSON (no msgpack map is valid UTF-8), anything else msgpack. A query is answered in the format it was
read as; what the service publishes (``…/joints``, ``…/result``) and records is msgpack, and a request is
recorded with its exact bytes on the channel of its format.
"""

from __future__ import annotations

import json
import math
import re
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

from service.core.goals import GOALS, PREFERENCES, Goal
from service.core.kernels.kinematics import pose_of
from service.core.kinematics import Array, FieldError, Instrument, check_finite_array, check_transform
from service.core.rotations import quaternion_from_matrix
from service.core.types import Prefer

ENCODING = "application/msgpack"
JSON_ENCODING = "application/json"
MSGPACK, JSON = "msgpack", "json"  # the two formats, named as MCAP message encodings (the recording's channels)
ENCODINGS = {MSGPACK: ENCODING, JSON: JSON_ENCODING}  # a format's Zenoh encoding (replies, published samples)
_DECLARED = {"application/msgpack": MSGPACK, "application/x-msgpack": MSGPACK, "application/json": JSON,
             "text/json": JSON}
_CONTROL = re.compile(rb"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")  # not text (tab, newline, return are)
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
    """The schema compiled to Python by fastjsonschema: the hot path (several times faster than
    jsonschema's validator: experiments/results/design_measurements.md)."""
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
    text = err.message
    if err.validator == "type" and (err.instance is None or isinstance(err.instance, bool)):
        # jsonschema names the value as Python does (None, True); the sender wrote JSON's or msgpack's nil
        text = json.dumps(err.instance) + text[len(repr(err.instance)):]
    text = text if len(text) <= 200 else text[:200] + "…"
    raise WireError(_field_path(err.absolute_path), text)


def wire_format(payload: bytes, encoding: str | None = None) -> str:
    """How a payload is read, :data:`MSGPACK` or :data:`JSON`: by its Zenoh ``encoding`` when that names one
    (``application/msgpack``, ``application/json``, ``text/json``; a ``;schema`` suffix is ignored), else by
    content: UTF-8 text (no control characters) is JSON, anything else msgpack (a msgpack map is never UTF-8)."""
    declared = _DECLARED.get((encoding or "").split(";", 1)[0].strip().lower())
    if declared is not None:
        return declared
    if not payload or _CONTROL.search(payload):
        return MSGPACK
    try:
        payload.decode("utf-8")
    except UnicodeDecodeError:
        return MSGPACK
    return JSON


def accepted(name: str = "target_pose") -> str:
    """What the service accepts for schema ``name``: the end of every message refusing a payload's encoding."""
    title = schema(name)["title"]
    return (f"the service accepts a {title} as a msgpack map (encoding {ENCODING}) or as a JSON object "
            f"(encoding {JSON_ENCODING}, or UTF-8 text), described by schemas/{name}.schema.json")


def _kind(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", bytes: "binary data",
            type(None): "nil"}.get(type(value), type(value).__name__)


def _preview(payload: bytes) -> str:
    text = payload[:40].decode("utf-8", errors="replace")
    return repr(text + ("…" if len(payload) > 40 else ""))


def unpack(payload: bytes, what: str = "payload", name: str = "target_pose") -> Any:
    """msgpack bytes to Python objects, bounded in size.

    :param name: the schema the payload should follow (named in the message when it is not msgpack at all).
    :raises WireError: when too large, not msgpack, a lone scalar followed by more bytes (text, JSON sent as
        msgpack: not a msgpack map), or trailing bytes after the message.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(what, f"{len(payload)} bytes, at most {MAX_PAYLOAD_BYTES} accepted")
    try:
        return msgpack.unpackb(
            payload, raw=False, strict_map_key=True, max_str_len=4096, max_bin_len=4096, max_array_len=64,
            max_map_len=64, max_ext_len=0,
        )
    except msgpack.ExtraData as extra:
        if isinstance(extra.unpacked, dict | list):
            raise WireError(what, "trailing bytes after the msgpack message") from None
        # ``{`` and ``h`` are whole msgpack messages (one-byte integers): text or JSON read as msgpack
        head = len(payload) - len(extra.extra)
        first = "its first byte is" if head == 1 else f"its first {head} bytes are"
        raise WireError(what, f"not a msgpack map: {first} a whole msgpack message ({_kind(extra.unpacked)}) "
                              f"and {len(extra.extra)} more bytes follow ({_preview(payload)}); {accepted(name)}"
                        ) from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise WireError(what, f"not a valid msgpack message ({type(exc).__name__}: {exc})") from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def load_json(payload: bytes, what: str = "payload", name: str = "target_pose") -> Any:
    """JSON bytes (UTF-8) to Python objects, bounded in size; ``NaN`` and ``Infinity`` are not JSON.

    :raises WireError: when too large, not UTF-8, or not valid JSON.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(what, f"{len(payload)} bytes, at most {MAX_PAYLOAD_BYTES} accepted")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise WireError(what, f"not UTF-8 text, so not JSON ({exc.reason} at byte {exc.start}); "
                              f"{accepted(name)}") from None
    try:
        return json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise WireError(what, f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno} of "
                              f"{_preview(payload)}); {accepted(name)}") from None
    except (ValueError, RecursionError) as exc:  # a constant, an integer of too many digits, too deep
        raise WireError(what, f"not valid JSON ({type(exc).__name__}: {exc}); {accepted(name)}") from None


def decode_message(payload: bytes, encoding: str | None = None, what: str = "payload",
                   name: str = "target_pose") -> Any:
    """A payload's objects, read as :func:`wire_format` says (``encoding``: the sample's Zenoh encoding, or a
    format, :data:`MSGPACK` or :data:`JSON`, as the recording's channels name them).

    :raises WireError: as :func:`unpack` or :func:`load_json`.
    """
    fmt = encoding if encoding in (MSGPACK, JSON) else wire_format(payload, encoding)
    return load_json(payload, what, name) if fmt == JSON else unpack(payload, what, name)


def _json_value(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_value(v) for v in value]
    return value


def json_bytes(message: Any) -> bytes:
    """A message (the same map as msgpack's) as JSON bytes, UTF-8, non-ASCII kept; a non-finite number (which
    JSON has not) as ``null``."""
    return json.dumps(_json_value(message), ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode()


def _finite(values: Any, field: str) -> Array:
    """``values`` (a list the schema has shaped) as an array, all finite: the kinematics' own check."""
    with _as_wire_error():
        return check_finite_array(values, field, np.shape(values), batch=False)


def _joint_values(values: Any, field: str, instrument: Instrument) -> Array:
    """``values`` as one finite value per joint of ``instrument`` (the schema allows 1 to 8: any description's).

    :raises WireError: naming ``field``, for another count than the instrument's joints, or a non-finite value.
    """
    if len(values) != instrument.dof:
        raise WireError(field, f"expected {instrument.dof} joint values (one per joint of "
                               f"{instrument.description.name!r}, mm then rad), got {len(values)}")
    return _finite(values, field)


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


@dataclass(frozen=True, slots=True)
class TargetRequest:
    """A validated TargetPose.

    :param id: echoed back.
    :param target2base: ``(4, 4)`` target tip pose, mm.
    :param seed: ``(J,)`` start configuration, or ``None``.
    :param tolerance: requested tolerance (either bound may be left out), or ``None`` (the model's).
    :param allow_approximate: command the best effort of an unreachable target.
    :param stamp_ns: sender's time, or ``None``.
    :param goal: what the target asks (:mod:`service.core.goals`): ``pose``, ``position`` (its orientation
        is the identity and unused) or ``position_priority``.
    :param deadline_us: the solve's time budget, µs, or ``None`` (the instrument's).
    :param prefer: which solution where the goal leaves freedom (:mod:`service.core.goals`), or ``None`` (the
        instrument's).
    """

    id: str | int
    target2base: Array
    seed: Array | None
    tolerance: RequestedTolerance | None
    allow_approximate: bool
    stamp_ns: int | None
    goal: Goal = "pose"
    deadline_us: float | None = None
    prefer: Prefer | None = None


def request_id_of(message: Any) -> str | int | None:
    """The id of a (possibly invalid) message, if it has a usable one: rejections echo it."""
    if isinstance(message, dict):
        rid = message.get("id")
        if isinstance(rid, str) and 0 < len(rid) <= 128:
            return rid
        if isinstance(rid, int) and not isinstance(rid, bool) and -(2**63) <= rid < 2**63:
            return rid
    return None


def quaternion_norm(quat: list[float]) -> float:
    """The norm of a quaternion of four Python floats (the decoder's one computation of it, both paths)."""
    x, y, z, w = quat
    return math.sqrt(x * x + y * y + z * z + w * w)


def pose_matrix(position: list[float], quat: list[float], norm: float) -> Array:
    """``(4, 4)`` the pose of a position (mm) and a quaternion of norm ``norm`` (normalized here), from Python
    floats: the decoder's one construction of a target, both paths (compiled,
    :func:`~service.core.kernels.kinematics.pose_of`: :func:`~service.core.rotations.rotation_rows`'s numbers)."""
    return pose_of(position[0], position[1], position[2], quat[0], quat[1], quat[2], quat[3], norm)


_COMMON_KEYS = frozenset(("id", "position", "orientation", "allow_approximate", "stamp_ns", "priority", "deadline_us",
                         "prefer"))
MAX_DEADLINE_US = float(schema("target_pose")["properties"]["deadline_us"]["maximum"])  # a deadline's bound, µs
_EXACT = float(2**53)  # integers up to here are floats exactly, as numpy converts them


def _common_floats(values: Any, n: int) -> list[float] | None:
    """``values`` as ``n`` finite Python floats when it is a list of ``n`` plain numbers, else ``None``."""
    if type(values) is not list or len(values) != n:
        return None
    out = []
    for v in values:
        kind = type(v)
        if kind is int:
            if not -_EXACT <= v <= _EXACT:
                return None
            v = float(v)
        elif kind is not float or not math.isfinite(v):
            return None
        out.append(v)
    return out


def common_target(message: Any, workspace: Workspace, goals: tuple[str, ...] = GOALS) -> TargetRequest | None:
    """The :class:`TargetRequest` of the common request, a pose by position and quaternion (with at most an id,
    ``allow_approximate``, ``stamp_ns``, ``priority``, ``deadline_us``, ``prefer``) that every check accepts, built
    without the schema validator or numpy's per-field calls; ``None`` for anything else, which :func:`decode_target`
    then decodes in full (and refuses, when it must, with the full decoder's message).

    It accepts only what the full decoder accepts, into the same request bit for bit (tests/test_wire.py checks
    both over the refusal catalogue and random requests): the same types as the schema (a number is a float or
    an integer, not a boolean), finite numbers, the quaternion's norm computed the same way
    (:func:`quaternion_norm`), the same pose (:func:`pose_matrix`), a goal the solver serves, and a position
    inside the workspace's box (beyond the box, within its margin, is the full decoder's)."""
    if type(message) is not dict or not message.keys() <= _COMMON_KEYS:
        return None
    rid = message.get("id")
    if type(rid) is int:
        if not -(2**63) <= rid < 2**63:
            return None
    elif type(rid) is not str or not 0 < len(rid) <= 128:
        return None
    position = _common_floats(message.get("position"), 3)
    quat = _common_floats(message.get("orientation"), 4)
    if position is None or quat is None:
        return None
    allow = message.get("allow_approximate", False)
    stamp = message.get("stamp_ns")
    priority = message.get("priority", "pose")
    if type(allow) is not bool or (stamp is not None and (type(stamp) is not int or not 0 <= stamp < 2**64)):
        return None
    if priority == "pose" and type(priority) is str:
        goal: Goal = "pose"
    elif priority == "position" and type(priority) is str:
        goal = "position_priority"
    else:
        return None
    deadline = None
    if "deadline_us" in message:
        value = _common_floats([message["deadline_us"]], 1)
        if value is None or not 0.0 < value[0] <= MAX_DEADLINE_US:
            return None
        deadline = value[0]
    prefer = message.get("prefer")
    if prefer is not None and (type(prefer) is not str or prefer not in PREFERENCES):
        return None
    norm = quaternion_norm(quat)
    if goal not in goals or not abs(norm - 1.0) <= QUATERNION_NORM_TOL:
        return None
    lo, hi = workspace.lower_mm, workspace.upper_mm
    if not (lo[0] <= position[0] <= hi[0] and lo[1] <= position[1] <= hi[1] and lo[2] <= position[2] <= hi[2]):
        return None
    return TargetRequest(id=rid, target2base=pose_matrix(position, quat, norm), seed=None, tolerance=None,
                         allow_approximate=allow, stamp_ns=stamp, goal=goal, deadline_us=deadline,
                         prefer=prefer)


def decode_target(payload: bytes, instrument: Instrument, workspace: Workspace,
                  encoding: str | None = None, goals: tuple[str, ...] = GOALS) -> TargetRequest:
    """Bytes of a TargetPose to a :class:`TargetRequest`.

    :param encoding: the sample's Zenoh encoding, or a format (:func:`decode_message`); ``None``: by content.
    :param goals: the goals the solver serves (:attr:`~service.solvers.policy.PolicySolver.goals`); a request
        for another is refused.
    :raises WireError: naming the first problem: size, msgpack or JSON, schema, finiteness, quaternion norm,
        rotation properness, a goal the solver does not serve, seed limits, workspace.
    """
    message = decode_message(payload, encoding)
    common = common_target(message, workspace, goals)  # the common request, accepted without the full checks
    return common if common is not None else full_target(message, instrument, workspace, goals)


def full_target(message: Any, instrument: Instrument, workspace: Workspace, goals: tuple[str, ...] = GOALS
                ) -> TargetRequest:
    """A decoded TargetPose's objects to a :class:`TargetRequest` through every check (the schema, then the rules
    no schema says), for any request; :func:`decode_target` takes the common one by :func:`common_target` first.

    :raises WireError: as :func:`decode_target`.
    """
    check_schema("target_pose", message)
    # Finite but huge numbers (1e308) overflow in the norms below: the checks then refuse them, quietly.
    with np.errstate(over="ignore", invalid="ignore"):
        return _target_request(message, instrument, workspace, goals)


def goal_of(message: dict[str, Any]) -> Goal:
    """The goal a valid TargetPose asks for (:mod:`service.core.goals`): a position without an orientation is
    a position goal; ``"priority": "position"`` makes a full pose position-first; else a pose."""
    if "matrix" not in message and "orientation" not in message:
        return "position"
    return "position_priority" if message.get("priority") == "position" else "pose"


def _target_request(message: dict[str, Any], instrument: Instrument, workspace: Workspace,
                    goals: tuple[str, ...]) -> TargetRequest:
    if "matrix" in message:
        with _as_wire_error():  # finite, orthonormal, determinant +1, last row 0 0 0 1
            T = check_transform(message["matrix"], "matrix", batch=False, atol=ROTATION_TOL)
    else:
        position = _finite(message["position"], "position")
        T = np.eye(4)  # a position goal's orientation is the identity: no solver reads it
        if "orientation" in message:
            quat = _finite(message["orientation"], "orientation").tolist()
            norm = quaternion_norm(quat)
            if abs(norm - 1.0) > QUATERNION_NORM_TOL:
                raise WireError("orientation", f"quaternion [qx, qy, qz, qw] has norm {norm:.9g}, expected 1 "
                                               f"within {QUATERNION_NORM_TOL}")
            T = pose_matrix(position.tolist(), quat, norm)
        else:
            T[:3, 3] = position
    goal = goal_of(message)
    if goal not in goals:
        field = "orientation" if goal == "position" else "priority"
        what = {"position": "a position goal (a target without an orientation)",
                "position_priority": "a pose with the position first (priority: position)"}.get(goal, goal)
        raise WireError(field, f"{what}: the served model solves {', '.join(goals)} goals only (its metadata "
                               "endo_ik.goals); give a full pose, or serve a model trained for this goal")
    outside = workspace.distance_outside_mm(T[:3, 3])
    if outside > workspace.margin_mm:
        raise WireError(
            "position" if "position" in message else "matrix",
            f"target at {np.round(T[:3, 3], 3).tolist()} mm lies {outside:.1f} mm outside the workspace "
            f"(x {workspace.bounds_text()}); at most {workspace.margin_mm:g} mm is accepted as a best-effort target",
        )
    seed = None
    if "seed" in message:
        seed = _joint_values(message["seed"], "seed", instrument)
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
        allow_approximate=bool(message.get("allow_approximate", False)), stamp_ns=stamp, goal=goal,
        deadline_us=float(message["deadline_us"]) if "deadline_us" in message else None,
        prefer=message.get("prefer"),
    )


def decode_joint_state(payload: bytes, instrument: Instrument, encoding: str | None = None) -> Array:
    """Bytes of a JointState (msgpack or JSON, as :func:`decode_target`) to q ``(J,)``, inside the limits
    within 1e-6 (then clamped onto them).

    :raises WireError: as :func:`decode_target`.
    """
    message = decode_message(payload, encoding, name="joint_state")
    check_schema("joint_state", message)
    q = _joint_values(message["q"], "q", instrument)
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
        grid = np.meshgrid(*zip(instrument.lower, instrument.upper, strict=True))
        corners = np.array(grid).reshape(instrument.dof, -1).T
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


def pose_fields(target2base: Array) -> dict[str, list[float]]:
    """A TargetPose's ``position`` (mm) and ``orientation`` (unit quaternion, scalar last) of a ``(4, 4)`` pose:
    what a client sends for a target it holds as a matrix (the decoder's inverse)."""
    T = np.asarray(target2base, dtype=np.float64)
    return {"position": T[:3, 3].tolist(), "orientation": quaternion_from_matrix(T[:3, :3]).tolist()}


def floats(values: Array) -> list[float]:
    """``values`` flattened to Python floats."""
    listed: list[float] = np.asarray(values, dtype=np.float64).ravel().tolist()
    return listed
