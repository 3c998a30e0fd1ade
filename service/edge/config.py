"""The service's configuration: frozen dataclasses built once at start-up (from the command line) and passed down."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class ZenohSettings:
    """:param mode: peer, client or router. :param listen, connect: endpoints (``tcp/host:port``).
    :param config_file: a Zenoh JSON5 file applied first. :param scout: allow multicast scouting."""

    mode: str = "peer"
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    scout: bool = False

    def build(self) -> zenoh.Config:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"--mode: expected peer, client or router, got {self.mode!r}")
        config = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        if self.listen and self.mode != "client":
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.scout))
        return config


@dataclass(frozen=True)
class InstrumentSpec:
    """An instrument to serve: its id and its model (``None``: the shipped one)."""

    name: str
    model: Path | None = None
    polish: bool = False

    @classmethod
    def parse(cls, text: str) -> InstrumentSpec:
        """``NAME`` or ``NAME=MODEL.onnx``; NAME is one key chunk (letters, digits, ``_``, ``-``)."""
        name, _, model = text.partition("=")
        if not name or not all(c.isalnum() or c in "_-" for c in name):
            raise ValueError(
                f"--instrument: expected NAME or NAME=MODEL with NAME of letters, digits, _ or -, got {text!r}"
            )
        return cls(name, Path(model) if model else None)


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``serve`` needs, built once from the command line."""

    prefix: str = "endo/ik"
    instruments: tuple[InstrumentSpec, ...] = (InstrumentSpec("left"),)
    recordings: Path = Path("recordings")
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    rotate_bytes: int = 256 * 1024 * 1024
    rotate_seconds: float = 3600.0
    flush_seconds: float = 1.0
    summary_seconds: float = 10.0
    instrument_description: Path | None = None
    viz: str = "off"  # Foxglove channels: "final" (per request), "steps" (every command), "off"

    def __post_init__(self) -> None:
        if not self.prefix or self.prefix.startswith("/") or self.prefix.endswith("/") or any(
            c in self.prefix for c in "*$?#"
        ):
            raise ValueError(f"--prefix: expected a key expression like endo/ik, got {self.prefix!r}")
        names = [i.name for i in self.instruments]
        if len(set(names)) != len(names):
            raise ValueError(f"--instrument: each instrument once, got {names}")


@dataclass(frozen=True)
class InstrumentSettings:
    """:param name: instrument id in the keys. :param near_position_mm, near_orientation_deg: a target this close
    to the current tip is commanded as its final q only (else the path's steps, then the final one)."""

    name: str
    near_position_mm: float = 1.0
    near_orientation_deg: float = 1.0
    home_q: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)


def default_recordings() -> Path:
    return Path(os.environ.get("ENDO_IK_RECORDINGS", "recordings"))
