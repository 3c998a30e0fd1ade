"""``endo-ik client``: publish or query one target and print the result and the joint commands.

Also the ``health`` check the Docker image runs: the liveliness token is present and the
instrument's status queryable answers (its worker is alive). The settings, :class:`ClientSettings`,
live in :mod:`service.edge.config` beside the service's (the same defaults).
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import msgpack
import zenoh

from service.edge.config import ClientSettings
from service.edge.wire import ENCODING, pack

__all__ = ["ClientSettings", "ServiceUnreachable", "health", "solve"]


class ServiceUnreachable(ConnectionError):
    """No Zenoh session could be opened to the service's endpoints."""


def solve(settings: ClientSettings, request: dict[str, Any], query: bool) -> tuple[dict[str, Any] | None, list[dict]]:
    """Send ``request`` (a TargetPose map); returns the IKResult (``None`` on time-out) and the commands seen.

    :raises ServiceUnreachable: when no session to ``settings.connect`` opens.
    """
    commands: list[dict[str, Any]] = []
    results: list[dict[str, Any]] = []
    done = threading.Event()

    def on_joints(sample: zenoh.Sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if msg.get("id") == request["id"]:
            commands.append(msg)

    def on_result(sample: zenoh.Sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if msg.get("id") == request["id"] or (msg.get("id") is None and msg.get("status") == "rejected"):
            results.append(msg)
            done.set()

    try:
        session_cm = zenoh.open(settings.zenoh_config())
    except zenoh.ZError as err:
        raise ServiceUnreachable(f"cannot reach the service at {list(settings.connect)}: {err}") from None
    with session_cm as session:
        session.declare_subscriber(settings.key("joints"), on_joints)
        session.declare_subscriber(settings.key("result"), on_result)
        time.sleep(0.3)  # let the subscriptions reach the service before the target does
        if query:
            for reply in session.get(settings.key("solve"), payload=pack(request), encoding=ENCODING,
                                     timeout=settings.timeout_s):
                body = reply.ok if reply.ok is not None else reply.err
                if body is not None:
                    results.append(msgpack.unpackb(body.payload.to_bytes()))
                break
            done.wait(1.0)  # the published result and commands follow the reply
        else:
            session.put(settings.key("target"), pack(request), encoding=ENCODING)
            done.wait(settings.timeout_s)
        time.sleep(0.1)
    return (results[0] if results else None), sorted(commands, key=lambda c: c["step"])


def health(settings: ClientSettings) -> tuple[bool, str]:
    """Whether the instrument's service is alive (liveliness token) and answering (status query)."""
    try:
        session_cm = zenoh.open(settings.zenoh_config())
    except zenoh.ZError as err:
        return False, f"cannot reach {list(settings.connect)}: {err}"
    with session_cm as session:
        tokens = list(session.liveliness().get(settings.key("alive"), timeout=settings.timeout_s))
        if not any(t.ok is not None for t in tokens):
            return False, f"no liveliness token on {settings.key('alive')}"
        for reply in session.get(settings.key("status"), timeout=settings.timeout_s):
            if reply.ok is not None:
                status = msgpack.unpackb(reply.ok.payload.to_bytes())
                return True, json.dumps(status)
        return False, f"no answer on {settings.key('status')} within {settings.timeout_s} s"
