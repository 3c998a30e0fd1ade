"""Who may do what: the roles, the users of a site, and the Zenoh configurations that enforce them.

The users are data (an access table such as ``config/access.json``): each user (a Zenoh user name with a
password, or a certificate's common name) has a role and instruments (``*``: every instrument). The roles are
:data:`ROLES`: per role, which Zenoh messages may cross a node's transports on which of an instrument's keys
(``<prefix>/<instrument>/<kind>``, the kinds :data:`~service.edge.config.KEY_KINDS` the service declares), and in
which direction (``ingress``: from the user to the node; ``egress``: from the node to the user). Everything else
is denied (``default_permission: "deny"``) and dropped on arrival.

Every configuration made here, for the service, a router or a client, is also hardened the same way
(:func:`hardened`): multicast scouting off, gossip off (a peer cannot learn another peer's locators through the
service and route around its rules), and a bound on the size of any message a link receives.

:mod:`service.edge.site` writes whole sites from these (a loopback demo with passwords, a site with mutual TLS);
``scripts/make_access_configs.py`` writes the committed examples of ``config/``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from service.edge.config import KEY_KINDS

# The largest message a link of ours takes, bytes: a target is at most 16 KiB (the decoder's bound), and Zenoh
# would otherwise assemble up to 1 GiB from fragments before the service sees a byte of it.
MAX_MESSAGE_BYTES = 64 * 1024

LIVELINESS_WATCH = ("declare_liveliness_subscriber", "liveliness_query")
TOKENS = ("alive", "recording")  # the service's liveliness tokens: it serves; it records

# role -> (flow, messages, kinds): what may cross the node's transports with a user of that role.
# ingress: the user's messages to the node; egress: the node's (or another user's) to the user.
ROLES: dict[str, tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...]] = {
    # The service itself when it reaches a node that enforces this configuration through another session (a
    # second service process, or the service behind a router that loads it): it publishes its outputs, declares
    # its queryables and its liveliness tokens, and receives the targets, joint states and queries.
    "service": (
        ("ingress", ("put",), ("joints", "result")),
        ("ingress", ("declare_subscriber",), ("target", "joint_state")),
        ("egress", ("put",), ("target", "joint_state")),
        # who subscribes to its outputs: a publisher sends only where it knows of a subscriber
        ("egress", ("declare_subscriber",), ("joints", "result")),
        ("ingress", ("declare_queryable",), ("solve", "status", "ping")),
        ("egress", ("query",), ("solve", "status", "ping")),
        ("ingress", ("reply",), ("solve", "status", "ping")),
        ("ingress", ("liveliness_token",), TOKENS),
        # its own health check (`endo-ik health --self` in its container) asks with its identity: the tokens, the status
        ("ingress", ("query",), ("status",)),
        ("egress", ("reply",), ("status",)),
        ("ingress", LIVELINESS_WATCH, TOKENS),
        ("egress", ("liveliness_token",), TOKENS),
    ),
    # A console: puts targets and queries solve and status of its instruments (and ping, the bare round trip it
    # measures latency against), and sees their answers.
    "console": (
        ("ingress", ("put",), ("target",)),
        # that the service subscribes and answers: a declared publisher or querier sends only where it knows of one
        ("egress", ("declare_subscriber",), ("target",)),
        ("egress", ("declare_queryable",), ("solve", "status", "ping")),
        ("ingress", ("query",), ("solve", "status", "ping")),
        ("egress", ("reply",), ("solve", "status", "ping")),
        ("ingress", ("declare_subscriber",), ("joints", "result")),
        ("egress", ("put",), ("joints", "result")),
        ("ingress", LIVELINESS_WATCH, TOKENS),
        ("egress", ("liveliness_token",), TOKENS),
    ),
    # The robot's bridge: alone reports its instrument's measured joint state; receives the joint commands.
    "robot": (
        ("ingress", ("put",), ("joint_state",)),
        ("egress", ("declare_subscriber",), ("joint_state",)),
        ("ingress", ("declare_subscriber",), ("joints",)),
        ("egress", ("put",), ("joints",)),
        ("ingress", LIVELINESS_WATCH, TOKENS),
        ("egress", ("liveliness_token",), TOKENS),
    ),
    # A monitor: subscribes to the service's outputs and queries status; nothing else.
    "monitor": (
        ("egress", ("declare_queryable",), ("status",)),
        ("ingress", ("declare_subscriber",), ("joints", "result")),
        ("egress", ("put",), ("joints", "result")),
        ("ingress", ("query",), ("status",)),
        ("egress", ("reply",), ("status",)),
        ("ingress", LIVELINESS_WATCH, TOKENS),
        ("egress", ("liveliness_token",), TOKENS),
    ),
}


def check_access(access: dict[str, Any], where: str = "access table") -> dict[str, Any]:
    """An access table, checked: a prefix, and per user a known role and a list of instruments.

    :raises ValueError: naming the user and what is wrong.
    """
    if not isinstance(access.get("prefix"), str) or not isinstance(access.get("users"), dict) \
            or not access["users"]:
        raise ValueError(f"{where}: expected {{'prefix': ..., 'users': {{USER: {{'role': ..., "
                         f"'instruments': [...]}}}}}}")
    for user, entry in access["users"].items():
        if entry.get("role") not in ROLES:
            raise ValueError(f"{where}: user {user!r}: role {entry.get('role')!r}, expected one of {', '.join(ROLES)}")
        instruments = entry.get("instruments")
        if not instruments or not all(isinstance(i, str) and i and "/" not in i for i in instruments):
            raise ValueError(f"{where}: user {user!r}: instruments: expected names or '*', got {instruments!r}")
    return access


def load_access(path: Path) -> dict[str, Any]:
    """An access table file (``config/access.json``), checked (:func:`check_access`)."""
    return check_access(json.loads(path.read_text()), str(path))


def access_control(access: dict[str, Any], subject_field: str) -> dict[str, Any]:
    """The ``access_control`` section: default deny, one subject per user, its role's rules on its instruments.

    :param subject_field: how a user is recognised: ``usernames`` (user and password) or ``cert_common_names``.
    """
    prefix = access["prefix"]
    for role, grants in ROLES.items():
        for _, _, granted in grants:
            if not set(granted) <= set(KEY_KINDS):
                raise ValueError(f"role {role}: {sorted(set(granted) - set(KEY_KINDS))} are no keys the service "
                                 f"declares ({', '.join(KEY_KINDS)})")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for user, entry in access["users"].items():
        role, instruments = entry["role"], entry["instruments"]
        scope = ",".join(instruments)
        ids = []
        for flow, messages, kinds in ROLES[role]:
            rule_id = f"{role} {scope}: {flow} {' '.join(messages)} on {' '.join(kinds)}"
            if rule_id not in {r["id"] for r in rules}:
                rules.append({
                    "id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
                    "key_exprs": [key_expr(prefix, i, k) for i in instruments for k in kinds],
                })
            ids.append(rule_id)
        subjects.append({"id": user, subject_field: [user]})
        policies.append({"id": f"{user} is {role} of {scope}", "rules": ids, "subjects": [user]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def key_expr(prefix: str, instrument: str, kind: str) -> str:
    """An instrument's key in an access rule; the prefix ``**`` (any prefix) with instrument ``*`` is ``**/kind``
    (Zenoh's canonical form: every key of that kind, whatever the prefix: the local demo's)."""
    return f"**/{kind}" if prefix == "**" and instrument == "*" else f"{prefix}/{instrument}/{kind}"


def hardened(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` with what every configuration of ours holds: no multicast scouting, no gossip, a bound on the
    size of a received message (:data:`MAX_MESSAGE_BYTES`)."""
    out = dict(config)
    out["scouting"] = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    transport = dict(out.get("transport", {}))
    transport["link"] = {**transport.get("link", {}), "rx": {"max_message_size": MAX_MESSAGE_BYTES}}
    out["transport"] = transport
    return out


def usrpwd_service(access: dict[str, Any], listen: str, user: str, password: str, dictionary: str,
                   mode: str = "peer") -> dict[str, Any]:
    """A service's (or, ``mode`` router, a router's) configuration with users and passwords from ``dictionary``."""
    return hardened({
        "mode": mode,
        "listen": {"endpoints": [listen]},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password, "dictionary_file": dictionary}}},
        "access_control": access_control(access, "usernames"),
    })


def tls_service(access: dict[str, Any], listen: str, ca: str, certificate: str, key: str,
                mode: str = "peer") -> dict[str, Any]:
    """A service's (or a router's) configuration reachable over mutual TLS only, users told apart by the common
    name of their certificate. The service's own certificate also identifies it to a router (``connect_*``)."""
    return hardened({
        "mode": mode,
        "listen": {"endpoints": [listen]},
        "transport": {"link": {"tls": {
            "root_ca_certificate": ca, "listen_certificate": certificate, "listen_private_key": key,
            "connect_certificate": certificate, "connect_private_key": key, "enable_mtls": True,
        }}},
        "access_control": access_control(access, "cert_common_names"),
    })


def usrpwd_client(connect: str, user: str, password: str) -> dict[str, Any]:
    """A client's configuration with its user and password: client mode, listening nowhere."""
    return hardened({"mode": "client", "connect": {"endpoints": [connect]},
                     "transport": {"auth": {"usrpwd": {"user": user, "password": password}}}})


def tls_client(connect: str, ca: str, certificate: str, key: str) -> dict[str, Any]:
    """A client's configuration with its certificate (mutual TLS): client mode, listening nowhere."""
    return hardened({"mode": "client", "connect": {"endpoints": [connect]}, "transport": {"link": {"tls": {
        "root_ca_certificate": ca, "connect_certificate": certificate, "connect_private_key": key,
        "enable_mtls": True}}}})


def render(head: str, config: dict[str, Any]) -> str:
    """A configuration file's text: the comment ``head``, then the configuration as JSON (which is JSON5), compact
    where it fits."""
    return head + _json(config, 0) + "\n"


def _json(value: Any, indent: int, width: int = 118) -> str:
    """``value`` as JSON: on one line if it fits in ``width`` from ``indent``, else one member a line."""
    flat = json.dumps(value, ensure_ascii=False)
    if indent + len(flat) <= width or not isinstance(value, dict | list) or not value:
        return flat
    pad = " " * (indent + 2)
    if isinstance(value, dict):
        members = [f"{pad}{json.dumps(k)}: {_json(v, indent + 2, width)}" for k, v in value.items()]
        return "{\n" + ",\n".join(members) + "\n" + " " * indent + "}"
    return "[\n" + ",\n".join(pad + _json(v, indent + 2, width) for v in value) + "\n" + " " * indent + "]"
