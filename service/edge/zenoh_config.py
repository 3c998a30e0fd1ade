"""Zenoh configurations, written once: the service's, a client's, and Zenoh's own log.

Order of a configuration: Zenoh's defaults, or the JSON5 file ``config_file``; then ``mode``, the
``listen`` endpoints (not in client mode), the ``connect`` endpoints, and multicast scouting (off
unless ``scout``). Every session this project opens (service, ``endo-ik client``/``health``, the
bench, the spawn harness, tests and scripts) is configured here.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import zenoh

MODES = ("peer", "client", "router")
LOG_LEVEL = "error"  # Zenoh's own log (to stdout) when RUST_LOG does not say otherwise

_log_started = False


def zenoh_config(mode: str, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: Path | str | None = None, scout: bool = False) -> zenoh.Config:
    """A Zenoh configuration; see the module's docstring for the order.

    :raises ValueError: for a mode other than peer, client or router.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode: expected one of {', '.join(MODES)}, got {mode!r}")
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen and mode != "client":
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(scout)))
    return config


def client_config(endpoints: str | Sequence[str]) -> zenoh.Config:
    """A client of the service (or of a router) at ``endpoints``: client mode, no multicast scouting."""
    return zenoh_config("client", connect=(endpoints,) if isinstance(endpoints, str) else tuple(endpoints))


def init_log(level: str = LOG_LEVEL) -> None:
    """Start Zenoh's own log once per process, at ``level`` unless ``RUST_LOG`` says otherwise."""
    global _log_started
    if not _log_started:
        zenoh.init_log_from_env_or(level)
        _log_started = True
