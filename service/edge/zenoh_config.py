"""Zenoh configurations, written once: the service's, a client's, and Zenoh's own log.

Order of a configuration: Zenoh's defaults, or the JSON5 file ``config_file``; then ``mode``, the
``listen`` endpoints (not in client mode), the ``connect`` endpoints, and multicast scouting (off
unless ``scout``). Every session this project opens (service, ``endo-ik client``/``health``, the
bench, the spawn harness, tests and scripts) is configured here.
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Sequence
from pathlib import Path

import zenoh

MODES = ("peer", "client", "router")
# Zenoh's own log (to stdout) when RUST_LOG does not say otherwise: off, since every error a user can meet comes
# back to the product as an exception and is said once in its words (error_text); RUST_LOG=zenoh=debug to dig
LOG_LEVEL = "off"

_log_started = False


def zenoh_config(mode: str, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: Path | str | None = None, scout: bool = False) -> zenoh.Config:
    """A Zenoh configuration; see the module's docstring for the order.

    :raises ValueError: for a mode other than peer, client or router.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode: expected one of {', '.join(MODES)}, got {mode!r}")
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    if config_file:
        _files_beside(config, Path(config_file).parent)
    config.insert_json5("mode", json.dumps(mode))
    if listen and mode != "client":
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(scout)))
    return config


FILE_SETTINGS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_certificate",
                 "transport/link/tls/listen_private_key", "transport/link/tls/connect_certificate",
                 "transport/link/tls/connect_private_key", "transport/auth/usrpwd/dictionary_file")


def _files_beside(config: zenoh.Config, folder: Path) -> None:
    """A configuration file's relative paths (certificates, keys, the password dictionary) read from the file's own
    folder when the file is there, so that a site's folder works wherever it is mounted; else as Zenoh reads
    them (from the working directory)."""
    for key in FILE_SETTINGS:
        try:
            value = json.loads(config.get_json(key))
        except (zenoh.ZError, ValueError):
            continue
        if isinstance(value, str) and value and not Path(value).is_absolute() and (folder / value).exists():
            config.insert_json5(key, json.dumps(str((folder / value).resolve())))


def client_config(endpoints: str | Sequence[str]) -> zenoh.Config:
    """A client of the service (or of a router) at ``endpoints``: client mode, no multicast scouting."""
    return zenoh_config("client", connect=(endpoints,) if isinstance(endpoints, str) else tuple(endpoints))


def init_log(level: str = LOG_LEVEL) -> None:
    """Start Zenoh's own log once per process, at ``level`` unless ``RUST_LOG`` says otherwise."""
    global _log_started
    if not _log_started:
        zenoh.init_log_from_env_or(level)
        _log_started = True


def _plain(text: str) -> str:
    """Zenoh's error text without its Rust source locations (`` at …/tcp.rs:61.``) and debug wrappers."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", text)
    m = re.search(r'Json5Err\(Message \{ msg: "(.*?)"', text)
    if m:
        text = m.group(1)
    return " ".join(text.split()).strip(" .")


def _host_port(endpoint: str) -> tuple[str, int] | None:
    m = re.fullmatch(r"(?:tcp|tls|quic|udp)/\[?([^\]]+?)\]?:(\d+)(?:[?#].*)?", endpoint)
    return (m.group(1), int(m.group(2))) if m else None


def _listens(endpoint: str) -> bool:
    """Whether anything accepts a TCP connection at ``endpoint`` (a TCP or TLS one; others: unknown, False)."""
    where = _host_port(endpoint)
    if where is None or not endpoint.startswith(("tcp/", "tls/")):
        return False
    try:
        with socket.create_connection(where, timeout=0.5):
            return True
    except OSError:
        return False


def error_text(err: BaseException, connect: Sequence[str] = ()) -> str:
    """A Zenoh error as one line in the product's words: what was wrong and what to change.

    :param connect: the endpoints the session tried to reach: a refused session is told apart from an endpoint
        where nothing listens (a TCP connection to it is tried).
    """
    text = _plain(str(err))
    if m := re.match(r"Endpoints must be of the form (\S+): (.*)", text):
        return f"not a Zenoh endpoint: {m.group(2)!r} (expected PROTOCOL/ADDRESS:PORT, such as tcp/HOST:PORT)"
    if m := re.match(r"Unicast not supported for (\S+) protocol", text):
        return f"no such Zenoh protocol: {m.group(1)!r} (expected tcp, tls, udp or quic, as in tcp/HOST:PORT)"
    if m := re.match(r"Can not create a new \w+ listener bound to (\S+): .*Address already in use", text):
        return f"cannot listen on {m.group(1)}: the address is in use (another service, or another program, there)"
    if text.startswith("Unable to connect to any of"):
        endpoints = list(connect) or re.findall(r"Single\(([^)]+)\)", text)
        listening = [e for e in endpoints if _listens(e)]
        if listening:
            return (f"{', '.join(listening)} refused this session: it accepts connections but not these credentials "
                    "(missing or wrong transport/auth/usrpwd user or password, or TLS certificate: see --config)")
        return f"nothing answers at {', '.join(endpoints) or 'the configured endpoints'} (no service or router " \
               "listens there, or it cannot be reached from here)"
    return text


def endpoints(config: zenoh.Config, which: str) -> tuple[str, ...]:
    """The ``listen`` or ``connect`` endpoints a configuration holds for its own mode (a client listens on none),
    wherever they came from: the options or a ``--config`` file."""
    mode = json.loads(config.get_json("mode") or '"peer"')
    if which == "listen" and mode == "client":
        return ()
    value = json.loads(config.get_json(f"{which}/endpoints") or "[]")
    if isinstance(value, dict):  # Zenoh's defaults hold them per mode: {"router": [...], "peer": [...]}
        value = value.get(mode)
    return tuple(value or ())
