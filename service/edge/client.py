"""``endo-ik client``: publish or query one target and print the result and the joint commands.

Also the ``health`` check the Docker image runs: the liveliness token is present, the
instrument's status queryable answers (its worker is alive) and its recording works. The settings,
:class:`ClientSettings`, live in :mod:`service.edge.config` beside the service's (the same defaults).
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
from service.edge.zenoh_config import endpoints, error_text

__all__ = ["ClientSettings", "ServiceUnreachable", "health", "no_answer_hint", "solve"]


class ServiceUnreachable(ConnectionError):
    """No Zenoh session could be opened to the service's endpoints."""


def _open(settings: ClientSettings) -> zenoh.Session:
    """A session to the service's endpoints.

    :raises ServiceUnreachable: in the product's words (:func:`~service.edge.zenoh_config.error_text`)."""
    config = settings.zenoh_config()
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        raise ServiceUnreachable(f"cannot reach the service: {error_text(err, endpoints(config, 'connect'))}") from None


def no_answer_hint(settings: ClientSettings) -> str:
    """Why a session that opened may get no answer: the endpoint it reached, and access when it is configured."""
    reached = ", ".join(endpoints(settings.zenoh_config(), "connect")) or "the configured endpoints"
    text = f"is the service running, serving {settings.key('*')}, and reachable at {reached}?"
    if settings.config_file is not None:
        text += (f" With access control ({settings.config_file}), a user whose role may not do this on "
                 f"{settings.instrument!r} is ignored without an answer: check its role and instruments")
    return text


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

    with _open(settings) as session:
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


def health(settings: ClientSettings, zid: str | None = None) -> tuple[bool, str]:
    """Whether the instrument's service is alive (liveliness token), answering (status query) and recording
    (the status's ``recording`` field: unhealthy, with why, while the recording fails).

    :param zid: count only an answer from this Zenoh session (``endo-ik health --self``: the service of this
        host or container, whatever else answers on its endpoint)."""
    try:
        session_cm = _open(settings)
    except ServiceUnreachable as err:
        return False, str(err)
    with session_cm as session:
        tokens = list(session.liveliness().get(settings.key("alive"), timeout=settings.timeout_s))
        if not any(t.ok is not None for t in tokens):
            return False, f"no liveliness token on {settings.key('alive')}"
        others = []
        target = zenoh.QueryTarget.ALL if zid is not None else zenoh.QueryTarget.BEST_MATCHING
        for reply in session.get(settings.key("status"), target=target, timeout=settings.timeout_s):
            replier = str(reply.replier_id.zid) if reply.replier_id is not None else None
            if zid is not None and replier != zid:
                others.append(replier)
                continue
            if reply.ok is not None:
                status = msgpack.unpackb(reply.ok.payload.to_bytes())
                recording = status.get("recording") or {}
                if recording.get("ok") is False:
                    return False, recording_failure(recording) + "; status " + status_text(status)
                return True, status_text(status)
        if others:
            return False, f"{settings.key('status')} answered by {others}, not by this service ({zid})"
        return False, f"no answer on {settings.key('status')} within {settings.timeout_s} s"


def status_text(status: dict[str, Any]) -> str:
    """A status map as one line of JSON: its times to 0.1 µs, non-ASCII as is."""
    return json.dumps({k: round(v, 1) if isinstance(v, float) else v for k, v in status.items()}, ensure_ascii=False)


def recording_failure(recording: dict[str, Any]) -> str:
    """One line for a failing recording (the status's ``recording`` field)."""
    since = recording.get("since_ns")
    for_s = f" for {max(0.0, (time.time_ns() - since) / 1e9):.0f} s" if isinstance(since, int) else ""
    return (f"recording fails{for_s}: {recording.get('cause')}; {recording.get('records_lost', 0)} records lost, "
            f"{recording.get('records_pending', 0)} held in memory")
