"""Write the service's Zenoh configurations with access control from the roles and the users.

    python scripts/make_access_configs.py           # rewrite config/zenoh-secure.json5, config/zenoh-tls.json5
                                                    # and every user's client configuration in config/clients/
    python scripts/make_access_configs.py --check   # exit 1 if a committed file differs from what would be written

The users are data: ``config/access.json`` names each user (a Zenoh user name in the user/password
configuration, a certificate's common name in the mutual-TLS one), its role and its instruments (``*``:
every instrument). The roles are :data:`ROLES` below: per role, which Zenoh messages may cross the
service's transports on which of an instrument's keys (``<prefix>/<instrument>/<kind>``, the layout
:class:`service.edge.node.InstrumentNode` declares), and in which direction (``ingress``: from the user
to the service; ``egress``: from the service to the user). Everything else is denied
(``default_permission: "deny"``) and dropped on arrival. ``tests/test_access.py`` checks that the
committed files are this script's output and that every key in them is one the node declares (the script
reads the node's key kinds from ``service/edge/node.py`` and refuses a role that names another).

Each user also gets its client configurations, ``config/clients/<user>.json5`` (user and password of the example
dictionary ``config/credentials.example.txt``, over TCP) and ``config/clients/<user>.tls.json5`` (its certificate
``certs/<user>.pem``, mutual TLS): ``endo-ik client --config config/clients/console-left.json5 …``, or any Zenoh
client's ``-c`` file. They connect to the service's endpoint on this host; change ``connect`` for another.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
ACCESS = ROOT / "config" / "access.json"
SECURE = ROOT / "config" / "zenoh-secure.json5"
TLS = ROOT / "config" / "zenoh-tls.json5"
CLIENTS = ROOT / "config" / "clients"
CREDENTIALS = "config/credentials.example.txt"  # the example dictionary, relative to the checkout
SECURE_ENDPOINT, TLS_ENDPOINT = "tcp/127.0.0.1:7447", "tls/localhost:7447"

NODE = ROOT / "service" / "edge" / "node.py"
KEY_FORMAT = "f'{prefix}/{self.name}/{k}'"  # how InstrumentNode builds an instrument's keys from their kinds

LIVELINESS_WATCH = ("declare_liveliness_subscriber", "liveliness_query")
TOKENS = ("alive", "recording")  # the service's liveliness tokens: it serves; it records

# role -> (flow, messages, kinds): what may cross the service's transports with a user of that role.
# ingress: the user's messages to the service; egress: the service's (or another user's) to the user.
ROLES: dict[str, tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...]] = {
    # The service itself when it reaches this node through another session (a second service process, or
    # the service behind a router that loads this configuration): it publishes its outputs, declares its
    # queryables and its liveliness token, and receives the targets, joint states and queries.
    "service": (
        ("ingress", ("put",), ("joints", "result")),
        ("ingress", ("declare_subscriber",), ("target", "joint_state")),
        ("egress", ("put",), ("target", "joint_state")),
        ("ingress", ("declare_queryable",), ("solve", "status", "ping")),
        ("egress", ("query",), ("solve", "status", "ping")),
        ("ingress", ("reply",), ("solve", "status", "ping")),
        ("ingress", ("liveliness_token",), TOKENS),
    ),
    # A console: puts targets and queries solve and status of its instruments, and sees their answers.
    "console": (
        ("ingress", ("put",), ("target",)),
        ("ingress", ("query",), ("solve", "status")),
        ("egress", ("reply",), ("solve", "status")),
        ("ingress", ("declare_subscriber",), ("joints", "result")),
        ("egress", ("put",), ("joints", "result")),
        ("ingress", LIVELINESS_WATCH, TOKENS),
        ("egress", ("liveliness_token",), TOKENS),
    ),
    # The robot's bridge: alone reports its instrument's measured joint state; receives the joint commands.
    "robot": (
        ("ingress", ("put",), ("joint_state",)),
        ("ingress", ("declare_subscriber",), ("joints",)),
        ("egress", ("put",), ("joints",)),
        ("ingress", LIVELINESS_WATCH, TOKENS),
        ("egress", ("liveliness_token",), TOKENS),
    ),
    # A monitor: subscribes to the service's outputs and queries status; nothing else.
    "monitor": (
        ("ingress", ("declare_subscriber",), ("joints", "result")),
        ("egress", ("put",), ("joints", "result")),
        ("ingress", ("query",), ("status",)),
        ("egress", ("reply",), ("status",)),
        ("ingress", LIVELINESS_WATCH, TOKENS),
        ("egress", ("liveliness_token",), TOKENS),
    ),
}


def node_key_kinds(node: Path = NODE) -> tuple[str, ...]:
    """The key kinds :class:`~service.edge.node.InstrumentNode` declares, read from its source: the
    ``self.keys = {k: f"{prefix}/{self.name}/{k}" for k in (...)}`` of its constructor."""
    for item in ast.walk(ast.parse(node.read_text())):
        if isinstance(item, ast.Assign) and [ast.unparse(t) for t in item.targets] == ["self.keys"]:
            value = item.value
            if not (isinstance(value, ast.DictComp) and ast.unparse(value.value) == KEY_FORMAT
                    and isinstance(value.generators[0].iter, ast.Tuple)):
                raise ValueError(f"{node}: self.keys is no longer {{k: {KEY_FORMAT} for k in (...)}}: "
                                 "update this script")
            return tuple(ast.literal_eval(value.generators[0].iter))
    raise ValueError(f"{node}: no self.keys assignment: update this script")


def load_access(path: Path = ACCESS) -> dict[str, Any]:
    """``config/access.json``, checked: a prefix, and per user a known role and a list of instruments."""
    access: dict[str, Any] = json.loads(path.read_text())
    for user, entry in access["users"].items():
        if entry["role"] not in ROLES:
            raise ValueError(f"{path}: user {user!r}: role {entry['role']!r}, expected one of {', '.join(ROLES)}")
        instruments = entry["instruments"]
        if not instruments or not all(isinstance(i, str) and i and "/" not in i for i in instruments):
            raise ValueError(f"{path}: user {user!r}: instruments: expected names or '*', got {instruments!r}")
    return access


def access_control(access: dict[str, Any], subject_field: str) -> dict[str, Any]:
    """The ``access_control`` section: default deny, one subject per user, its role's rules on its instruments."""
    prefix = access["prefix"]
    kinds = node_key_kinds()
    for role, grants in ROLES.items():
        for _, _, granted in grants:
            if not set(granted) <= set(kinds):
                raise ValueError(f"role {role}: {sorted(set(granted) - set(kinds))} are no keys the node declares "
                                 f"({', '.join(kinds)})")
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
                    "key_exprs": [f"{prefix}/{i}/{k}" for i in instruments for k in kinds],
                })
            ids.append(rule_id)
        subjects.append({"id": user, subject_field: [user]})
        policies.append({"id": f"{user} is {role} of {scope}", "rules": ids, "subjects": [user]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


SECURE_HEAD = """\
// Zenoh configuration for an endo-ik service that only known users may talk to, each as its role allows:
//   endo-ik serve --config config/zenoh-secure.json5
// GENERATED by scripts/make_access_configs.py from config/access.json (users, roles, instruments): edit
// those and run it again; tests/test_access.py fails when this file differs from its output.
// - every session must authenticate with a user and password from `dictionary_file`
//   (one `user:password` a line; a sha256 of the password is accepted too, see Zenoh's manual);
// - access control denies everything by default; each user may do what its role allows on its
//   instruments' keys (README, "Who may command"); anything else is dropped on arrival.
// Replace the example credentials before use, and keep the file readable by the service only.
"""

TLS_HEAD = """\
// Zenoh configuration for an endo-ik service reachable over TLS only, by clients holding a certificate
// signed by your CA (mutual TLS):
//   endo-ik serve --config config/zenoh-tls.json5
// GENERATED by scripts/make_access_configs.py from config/access.json (users, roles, instruments): edit
// those and run it again; tests/test_access.py fails when this file differs from its output.
// Put your own files at the paths below (PEM). Access control tells clients apart by the common name of
// their certificate (the user names of config/access.json): everything is denied by default, and each
// may do what its role allows on its instruments' keys (README, "Who may command"). A client sets
// `transport/link/tls` with `root_ca_certificate`, `connect_certificate`, `connect_private_key` and
// `enable_mtls: true`.
"""


def secure_config(access: dict[str, Any]) -> dict[str, Any]:
    return {
        "mode": "peer",
        "listen": {"endpoints": [SECURE_ENDPOINT]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {
            "user": "endo-ik-service", "password": "change-me-service",
            "dictionary_file": CREDENTIALS,
        }}},
        "access_control": access_control(access, "usernames"),
    }


def tls_config(access: dict[str, Any]) -> dict[str, Any]:
    return {
        "mode": "peer",
        "listen": {"endpoints": [TLS_ENDPOINT]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": "certs/ca.pem",
            "listen_certificate": "certs/service.pem",
            "listen_private_key": "certs/service-key.pem",
            "enable_mtls": True,
        }}},
        "access_control": access_control(access, "cert_common_names"),
    }


CLIENT_HEAD = """\
// Zenoh client configuration of {user} ({role} of {scope}) for {which}:
//   endo-ik client --config {path} ...     (or any Zenoh client's config file)
// GENERATED by scripts/make_access_configs.py from config/access.json: edit that and run it again.
// {secret}
"""


def client_configs(access: dict[str, Any], credentials: dict[str, str]) -> dict[Path, str]:
    """Each user's two client configurations: user and password over TCP, and its certificate over mutual TLS."""
    out = {}
    for user, entry in access["users"].items():
        if user not in credentials:
            raise ValueError(f"{CREDENTIALS}: no example credential for user {user!r} of {ACCESS.name}")
        base = {"mode": "client", "scouting": {"multicast": {"enabled": False}}}
        usrpwd = {**base, "connect": {"endpoints": [SECURE_ENDPOINT]},
                  "transport": {"auth": {"usrpwd": {"user": user, "password": credentials[user]}}}}
        tls = {**base, "connect": {"endpoints": [TLS_ENDPOINT]}, "transport": {"link": {"tls": {
            "root_ca_certificate": "certs/ca.pem", "connect_certificate": f"certs/{user}.pem",
            "connect_private_key": f"certs/{user}-key.pem", "enable_mtls": True}}}}
        scope = ", ".join(entry["instruments"])
        for path, config, which, secret in (
                (CLIENTS / f"{user}.json5", usrpwd, "config/zenoh-secure.json5",
                 "The password is the example dictionary's: replace both before use, and keep this file private."),
                (CLIENTS / f"{user}.tls.json5", tls, "config/zenoh-tls.json5",
                 f"Put its certificate of your CA (common name {user}) and its key at the paths below (PEM).")):
            head = CLIENT_HEAD.format(user=user, role=entry["role"], scope=scope, which=which,
                                      path=path.relative_to(ROOT), secret=secret)
            out[path] = render(head, config)
    return out


def render(head: str, config: dict[str, Any]) -> str:
    """The file's text: the comment, then the configuration as JSON (which is JSON5), compact where it fits."""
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


def outputs(access_path: Path = ACCESS) -> dict[Path, str]:
    """Each configuration file and the text it should hold."""
    access = load_access(access_path)
    credentials = dict(line.split(":", 1) for line in (ROOT / CREDENTIALS).read_text().split())
    return {SECURE: render(SECURE_HEAD, secure_config(access)), TLS: render(TLS_HEAD, tls_config(access)),
            **client_configs(access, credentials)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 if a file differs")
    args = parser.parse_args(argv)
    stale = []
    for path, text in outputs().items():
        if path.exists() and path.read_text() == text:
            continue
        if args.check:
            stale.append(path)
        else:
            path.parent.mkdir(exist_ok=True)
            path.write_text(text)
            print(f"wrote {path.relative_to(ROOT)}")
    for path in stale:
        print(f"{path.relative_to(ROOT)} differs from scripts/make_access_configs.py's output", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
