"""The service's configuration: frozen dataclasses built once at start-up and passed down.

:class:`ServiceConfig` is everything ``endo-ik serve`` needs: the key prefix, one
:class:`InstrumentSettings` per instrument, the :class:`ZenohSettings`, the :class:`RecorderConfig`,
the live viewer channels and the summary period. It is built from its defaults, then a settings file
(``endo-ik serve --settings FILE.json``, :meth:`ServiceConfig.from_file`), then the command line's
options on top. The file is the JSON form of :meth:`ServiceConfig.to_dict` (the same JSON the
recordings keep in their ``endo_ik`` metadata, ``configuration``); it names only what differs from
the defaults, refuses unknown keys, and its relative paths are relative to the file's folder.

The defaults of the command line (``endo-ik serve``, ``client``, ``health``) are the defaults here.
"""

from __future__ import annotations

import json
import math
import os
import types
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import zenoh

from service.core.goals import PREFERENCES
from service.core.kinematics import Instrument
from service.core.types import Prefer
from service.edge.identity import default_runtime_file
from service.edge.wire import MAX_DEADLINE_US
from service.edge.zenoh_config import MODES, client_config, zenoh_config

DEFAULT_PREFIX = "endo/ik"
MAX_RESTARTS = 64  # a best effort runs up to restarts + 1 loops: past this, a deadline is the better tool
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_INSTRUMENT = "left"
# The keys of an instrument, <prefix>/<instrument>/<kind>: what the node declares and the access rules name.
KEY_KINDS = ("target", "solve", "joints", "result", "joint_state", "alive", "status", "ping", "recording")
PRISMATIC_SPEED = 50.0  # mm/s: how fast a joint state may say a prismatic joint moved (max_joint_speed's default)
ROTATIONAL_SPEED = 6.0  # rad/s: the same for a rotational joint
DEFAULT_RECORDINGS = Path("recordings")
RECORDINGS_ENV = "ENDO_IK_RECORDINGS"  # the recordings folder when neither the file nor --recordings names one
ZENOH_CONFIG_ENV = "ZENOH_CONFIG"  # Zenoh's own convention: its JSON5 file, when none is named
VIZ_MODES = ("final", "steps", "off")  # Foxglove channels: per request, every command, none


class SettingsError(ValueError):
    """A configuration that cannot be served: the message names the setting and what was expected."""


def default_recordings() -> Path:
    return Path(os.environ.get(RECORDINGS_ENV) or DEFAULT_RECORDINGS)


def default_zenoh_config_file() -> Path | None:
    return Path(os.environ[ZENOH_CONFIG_ENV]) if os.environ.get(ZENOH_CONFIG_ENV) else None


def _check_name(name: str, where: str) -> None:
    if not name or not all(c.isalnum() or c in "_-" for c in name):
        raise SettingsError(f"{where}: expected a name of letters, digits, _ or - (one key chunk), got {name!r}")


@dataclass(frozen=True)
class ZenohSettings:
    """:param mode: peer, client or router. :param listen: endpoints (``tcp/host:port``); ``None``:
    :data:`DEFAULT_LISTEN`, or the config file's own when ``config_file`` is given. :param connect:
    endpoints to connect to. :param config_file: a Zenoh JSON5 file applied first (default
    ``$ZENOH_CONFIG``; none: the local demo's, :mod:`service.edge.site`). :param scout: allow multicast scouting.
    :param insecure: no access control and no authentication (a lab bench; said loudly at every start)."""

    mode: str = "peer"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    config_file: Path | None = field(default_factory=default_zenoh_config_file)
    scout: bool = False
    insecure: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SettingsError(f"zenoh.mode: expected one of {', '.join(MODES)}, got {self.mode!r}")

    @property
    def listen_endpoints(self) -> tuple[str, ...]:
        if self.listen is not None:
            return self.listen
        return () if self.config_file is not None else (DEFAULT_LISTEN,)

    def build(self) -> zenoh.Config:
        return zenoh_config(self.mode, self.listen_endpoints, self.connect, self.config_file, self.scout)


@dataclass(frozen=True)
class RecorderConfig:
    """:param folder: where files go (default ``$ENDO_IK_RECORDINGS`` or ``recordings``). :param max_bytes:
    rotate past this size. :param max_seconds: rotate past this age. :param flush_seconds: close and
    write the open chunk this often (bounds crash loss). :param require_recording: fail closed: while
    recording fails, targets and solves are rejected (default: served, the failure reported).
    :param keep_bytes: bound the folder's recordings to this total, oldest removed first (``None``: no
    bound). :param keep_seconds: remove recordings older than this (``None``: kept). :param pending_bytes:
    while recording fails, hold at most this much in memory for the next file; past it, records are dropped
    (counted, and stated in the next file)."""

    folder: Path = field(default_factory=default_recordings)
    max_bytes: int = 256 * 1024 * 1024
    max_seconds: float = 3600.0
    flush_seconds: float = 1.0
    require_recording: bool = False
    keep_bytes: int | None = None
    keep_seconds: float | None = None
    pending_bytes: int = 8 * 1024 * 1024

    def __post_init__(self) -> None:
        for name in ("max_bytes", "max_seconds", "flush_seconds", "pending_bytes"):
            if not getattr(self, name) > 0:
                raise SettingsError(f"recorder.{name}: expected a positive number, got {getattr(self, name)!r}")
        if self.keep_seconds is not None and not self.keep_seconds > 0:
            raise SettingsError(f"recorder.keep_seconds: expected a positive number, got {self.keep_seconds!r}")
        if self.keep_bytes is not None and not self.keep_bytes >= 2 * self.max_bytes:
            raise SettingsError(f"recorder.keep_bytes: expected at least two rotations ({2 * self.max_bytes} bytes: "
                                f"the open file and the one before it), got {self.keep_bytes!r}")


@dataclass(frozen=True)
class InstrumentSettings:
    """An instrument to serve.

    :param name: instrument id in the keys.
    :param description: its description file, or the name of a shipped one (``i2snake-5dof``, ``snake-6dof``);
        ``None``: Table I (:func:`service.core.description.resolve_description`).
    :param model: its ONNX policy (``None``: the shipped model whose family covers the description).
    :param goal_models: models for the goals its model lacks (a position model beside a pose model,
        :mod:`service.core.goals`); ``None``: the shipped ones whose family covers the description; empty: none
        (requests for those goals are then rejected).
    :param polish: polish its reached solves too (the opt-in polish; best efforts are always polished).
    :param near_position_mm, near_orientation_deg: a target this close to the current tip is commanded
        as its final q only (else the path's steps, then the final one).
    :param home_q: the configuration assumed commanded before the first request (mm, then rad); empty:
        every joint at 0 held inside its limits (the straight instrument).
    :param max_joint_speed: how fast each joint can move, mm/s for a prismatic joint, rad/s for the others
        (empty: :data:`PRISMATIC_SPEED` and :data:`ROTATIONAL_SPEED` per joint):
        a joint state that moved farther than this allows since the previous accepted one (or, for the
        first, since the start, from the last commanded q) is refused, not used as a start.
    :param joint_state_margin_s: added to the elapsed time of that bound (two states measured apart may
        arrive together; encoder noise), s.
    :param deadline_us: the deadline of a request that names none, µs (``None``: none, the model's step budget
        alone); a solve it cuts short answers ``timed_out`` (see the guide's deadlines).
    :param restarts: a best effort's restarts in place of the model's (``formulation.restarts``; ``None``: the
        model's): more reach more targets of a chain with many joints at the price of a best effort's time (the shared
        model's card); recorded in the formulation of the recording's metadata, which replay follows.
    :param prefer: which solution a request that names none is answered with where its goal leaves the
        instrument freedom (:mod:`service.core.goals`: ``nearest``, ``smooth`` or ``any``).
    :param family_only: serve the description only where a model's family covers it (a strict site); else one
        outside every family is measured at start and served if the measurement accepts it
        (:mod:`service.solvers.acceptance`).
    """

    name: str
    description: Path | None = None
    model: Path | None = None
    goal_models: tuple[Path, ...] | None = None
    polish: bool = False
    near_position_mm: float = 1.0
    near_orientation_deg: float = 1.0
    home_q: tuple[float, ...] = ()
    max_joint_speed: tuple[float, ...] = ()
    joint_state_margin_s: float = 0.02
    deadline_us: float | None = None
    family_only: bool = False
    restarts: int | None = None
    prefer: Prefer = "nearest"

    def __post_init__(self) -> None:
        _check_name(self.name, "instrument name")
        for name in ("near_position_mm", "near_orientation_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise SettingsError(f"instrument {self.name!r}: {name}: expected a finite number >= 0, got {value!r}")
        if not all(math.isfinite(v) for v in self.home_q):
            raise SettingsError(f"instrument {self.name!r}: home_q: expected finite numbers, got {list(self.home_q)}")
        if not all(math.isfinite(v) and v > 0 for v in self.max_joint_speed):
            raise SettingsError(f"instrument {self.name!r}: max_joint_speed: expected finite numbers > 0 "
                                f"(mm/s, then rad/s), got {list(self.max_joint_speed)}")
        if self.deadline_us is not None and (isinstance(self.deadline_us, bool)
                                              or not isinstance(self.deadline_us, int | float)
                                              or not 0 < self.deadline_us <= MAX_DEADLINE_US):
            raise SettingsError(f"instrument {self.name!r}: deadline_us: expected a number of microseconds in "
                                f"(0, {MAX_DEADLINE_US:.0f}], or null, got {self.deadline_us!r}")
        if self.restarts is not None and not (isinstance(self.restarts, int) and not isinstance(self.restarts, bool)
                                              and 0 <= self.restarts <= MAX_RESTARTS):
            raise SettingsError(f"instrument {self.name!r}: restarts: expected an integer in [0, {MAX_RESTARTS}], or "
                                f"null (the model's), got {self.restarts!r}")
        if self.prefer not in PREFERENCES:
            raise SettingsError(f"instrument {self.name!r}: prefer: expected one of {', '.join(PREFERENCES)}, "
                                f"got {self.prefer!r}")
        if not (math.isfinite(self.joint_state_margin_s) and self.joint_state_margin_s >= 0):
            raise SettingsError(f"instrument {self.name!r}: joint_state_margin_s: expected a finite number >= 0, "
                                f"got {self.joint_state_margin_s!r}")

    @classmethod
    def parse(cls, text: str) -> InstrumentSettings:
        """``NAME`` or ``NAME=DESCRIPTION`` (the command line's ``--instrument``: a description file or a shipped
        description's name)."""
        name, _, description = text.partition("=")
        _check_name(name, f"--instrument {text!r}: NAME or NAME=DESCRIPTION")
        if description.endswith(".onnx"):
            raise SettingsError(f"--instrument {text!r}: NAME=DESCRIPTION takes an instrument description (JSON); "
                                f"give its model with --model {name}={description}")
        return cls(name, Path(description) if description else None)

    def resolved(self, instrument: Instrument) -> InstrumentSettings:
        """These settings for ``instrument``: ``home_q`` and ``max_joint_speed`` filled in where empty, and checked
        (one value per joint, the home inside the limits).

        :raises SettingsError: naming the instrument and the setting.
        """
        joint_types, lower, upper = instrument.joint_types, instrument.lower.tolist(), instrument.upper.tolist()
        rest = tuple(min(max(0.0, lo), hi) for lo, hi in zip(lower, upper, strict=True))
        home = self.home_q or rest
        speed = self.max_joint_speed or tuple(PRISMATIC_SPEED if t == "prismatic" else ROTATIONAL_SPEED
                                              for t in joint_types)
        n = len(joint_types)
        if len(home) != n or not all(lo <= v <= hi for v, lo, hi in zip(home, lower, upper, strict=True)):
            raise SettingsError(f"instrument {self.name!r}: home_q: expected {n} joint values inside the limits "
                                f"(mm, then rad), got {list(home)}")
        if len(speed) != n:
            raise SettingsError(f"instrument {self.name!r}: max_joint_speed: expected {n} values, one per joint "
                                f"(mm/s, then rad/s), got {list(speed)}")
        return replace(self, home_q=tuple(home), max_joint_speed=tuple(speed))


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``serve`` needs. :param prefix: the keys' prefix. :param instruments: what is served.
    :param zenoh: the session. :param recorder: the MCAP files. :param summary_seconds: log a summary per
    instrument this often.
    :param viz: Foxglove channels: ``final`` (per request), ``steps`` (every command) or ``off``.
    :param runtime_file: where the running service writes who it is, for ``endo-ik health --self``
        (:mod:`service.edge.identity`; default ``$ENDO_IK_RUNTIME_FILE``, else none)."""

    prefix: str = DEFAULT_PREFIX
    instruments: tuple[InstrumentSettings, ...] = (InstrumentSettings(DEFAULT_INSTRUMENT),)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    summary_seconds: float = 10.0
    viz: str = "off"
    runtime_file: Path | None = field(default_factory=default_runtime_file)

    def __post_init__(self) -> None:
        if not self.prefix or self.prefix.startswith("/") or self.prefix.endswith("/") or any(
            c in self.prefix for c in "*$?#"
        ):
            raise SettingsError(f"prefix: expected a key expression like {DEFAULT_PREFIX}, got {self.prefix!r}")
        names = [i.name for i in self.instruments]
        if not names:
            raise SettingsError("instruments: expected at least one")
        if len(set(names)) != len(names):
            raise SettingsError(f"instruments: each instrument once, got {names}")
        if self.viz not in VIZ_MODES:
            raise SettingsError(f"viz: expected one of {', '.join(VIZ_MODES)}, got {self.viz!r}")
        if not self.summary_seconds > 0:
            raise SettingsError(f"summary_seconds: expected a positive number, got {self.summary_seconds!r}")

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (paths as strings): what a settings file holds, and what :meth:`from_dict` reads."""
        plain: dict[str, Any] = json.loads(json.dumps(asdict(self), default=str))
        return plain

    @classmethod
    def from_dict(cls, raw: Any, base: Path | None = None) -> ServiceConfig:
        """A configuration from its JSON form; only what differs from the defaults need be given.

        :param base: the folder relative paths are relative to (``None``: as given).
        :raises SettingsError: on an unknown key, a value of the wrong type or an invalid setting.
        """
        config: ServiceConfig = _build(cls, raw, "settings", base)
        return config

    @classmethod
    def from_file(cls, path: Path) -> ServiceConfig:
        """Read a settings file (JSON); relative paths in it are relative to its folder."""
        try:
            raw = json.loads(path.read_text())
        except OSError as err:
            raise SettingsError(f"settings file {path}: {err.strerror or err}") from None
        except json.JSONDecodeError as err:
            raise SettingsError(f"settings file {path}: not JSON: {err}") from None
        try:
            return cls.from_dict(raw, base=path.parent)
        except SettingsError as err:
            raise SettingsError(f"{path}: {err}") from None


@dataclass(frozen=True)
class ClientSettings:
    """A client of the service (``endo-ik client``, ``endo-ik health``). :param connect: endpoints of the
    service (or a router); empty: the config file's. :param prefix, instrument: the keys. :param timeout_s: how
    long to wait. :param config_file: a Zenoh JSON5 file applied first: the credentials or TLS certificates of a
    secured service (``config/``)."""

    connect: tuple[str, ...] = (DEFAULT_LISTEN,)
    prefix: str = DEFAULT_PREFIX
    instrument: str = DEFAULT_INSTRUMENT
    timeout_s: float = 5.0
    config_file: Path | None = None

    def zenoh_config(self) -> zenoh.Config:
        if self.config_file is None:
            return client_config(self.connect)
        return zenoh_config("client", connect=self.connect, config_file=self.config_file)

    def key(self, kind: str) -> str:
        return f"{self.prefix}/{self.instrument}/{kind}"


def _build(cls: Any, raw: Any, where: str, base: Path | None) -> Any:
    if not isinstance(raw, dict):
        raise SettingsError(f"{where}: expected an object, got {raw!r}")
    known = {f.name: f for f in fields(cls)}
    for key in raw:
        if key not in known:
            raise SettingsError(f"{where}: unknown key {key!r}; known: {', '.join(known)}")
    hints = typing.get_type_hints(cls)
    kwargs = {name: _value(hints[name], value, f"{where}.{name}", base) for name, value in raw.items()}
    missing = [f.name for f in known.values()
               if f.name not in kwargs and f.default is MISSING and f.default_factory is MISSING]
    if missing:
        raise SettingsError(f"{where}: missing key {missing[0]!r}")
    return cls(**kwargs)


def _value(hint: Any, value: Any, where: str, base: Path | None) -> Any:
    """``value`` (from JSON) as the type ``hint`` says, or a :class:`SettingsError` naming ``where``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):  # X | None
        if value is None and type(None) in args:
            return None
        (hint,) = [a for a in args if a is not type(None)]
        return _value(hint, value, where, base)
    if is_dataclass(hint):
        return _build(hint, value, where, base)
    if origin is tuple:
        if not isinstance(value, list):
            raise SettingsError(f"{where}: expected a list, got {value!r}")
        return tuple(_value(args[0], v, f"{where}[{i}]", base) for i, v in enumerate(value))
    if hint is Path:
        if not isinstance(value, str) or not value:
            raise SettingsError(f"{where}: expected a path (a string), got {value!r}")
        path = Path(value).expanduser()
        return base / path if base is not None and not path.is_absolute() else path
    if hint is bool:
        if not isinstance(value, bool):
            raise SettingsError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SettingsError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SettingsError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if origin is typing.Literal:
        if not isinstance(value, str) or value not in args:
            raise SettingsError(f"{where}: expected one of {', '.join(map(str, args))}, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise SettingsError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{where}: no reader for {hint!r}")  # a new field type: teach _value
