"""``endo-ik router``: a Zenoh router for a fleet, without installing Zenoh's own daemon (``zenohd``).

It is a zenoh-python session in router mode, the same library the service runs: services and clients connect
to it as clients and reach one another through it. Given the secure configuration (``--config
config/zenoh-secure.json5``), it authenticates every session and enforces the roles' access rules on its own
transports, as the service does on its own. Multicast scouting is off unless ``--scout``.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from service.edge.config import SettingsError
from service.edge.exposure import config_json, judge
from service.edge.zenoh_config import endpoints, error_text, init_log, zenoh_config

log = logging.getLogger("endo_ik.router")


def route(listen: Sequence[str], connect: Sequence[str] = (), config_file: Path | None = None, scout: bool = False,
          stop: threading.Event | None = None, insecure: bool = False) -> int:
    """Run a router until ``stop`` is set (or SIGINT/SIGTERM in the main thread); returns the exit code. Judged as
    the service is (:mod:`service.edge.exposure`): beyond this host, only with access control and encryption,
    unless ``insecure``.

    :raises SettingsError: for a configuration Zenoh refuses or a session that cannot open (a port in use).
    """
    stop = stop or threading.Event()
    init_log()
    try:
        config = zenoh_config("router", listen, connect, config_file, scout)
    except zenoh.ZError as err:
        raise SettingsError(f"zenoh config file {config_file}: {error_text(err)}" if config_file else
                            f"zenoh settings: {error_text(err)}") from None
    listening, reaching = endpoints(config, "listen"), endpoints(config, "connect")
    exposure = judge(config_json(config), listening, (), "")
    if exposure.refusals and not insecure:
        raise SettingsError(f"zenoh: refusing to route on {', '.join(listening)}: {'; '.join(exposure.refusals)}; "
                            "give it a site's configuration (endo-ik site init FOLDER; --config "
                            "FOLDER/router/router.json5), or --insecure for a lab bench")
    for warning in exposure.refusals + exposure.warnings if insecure else exposure.warnings:
        log.warning("%s%s", "INSECURE (--insecure): " if insecure else "", warning)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(config)
    except zenoh.ZError as err:
        raise SettingsError(f"zenoh: cannot open the router ({', '.join(listening) or 'no endpoint'}): "
                            f"{error_text(err, reaching)}") from None
    try:
        secured = "access control on" if json.loads(config.get_json("access_control/enabled")) else \
            "no access control: anyone who reaches it may put and query anything"
        log.info("endo-ik router ready: zenoh %s, listen %s, connect %s, %s", session.zid(),
                 ", ".join(listening) or "nowhere", ", ".join(reaching) or "none", secured)
        stop.wait()
        log.info("stopping")
    finally:
        session.close()
    return 0
