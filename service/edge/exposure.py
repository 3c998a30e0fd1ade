"""What a service exposes, judged before it starts: who can reach it, and whether they must say who they are.

The service refuses to start (:class:`~service.edge.config.SettingsError`, one line) where its Zenoh
configuration would let the network command the instrument, and says what to do instead:

- listening beyond this host (any endpoint not on loopback) without access control, or over a link that is not
  encrypted (TCP, UDP: targets and commands in clear, and a captured user/password handshake gives its password up
  offline): listen on ``tls/…`` with a site's configuration (``endo-ik site init``);
- beyond this host, a shipped example credential (a ``change-me`` password, the example dictionary) or a secret
  file (a password dictionary, a private key) that others may read;
- a service identity (its user, or its certificate's common name) that the access rules scope to other
  instruments than those it serves.

On loopback alone the same findings are warnings. ``--insecure`` (a lab bench) lifts the refusals, loudly.
"""

from __future__ import annotations

import ipaddress
import json
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

EXAMPLE_SECRET = re.compile(r"change-me")
ENCRYPTED = ("tls", "quic")


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/127.0.0.1:PORT``, ``tls/localhost:PORT``, ``tcp/[::1]:PORT``) is this host's
    loopback only (a wildcard address, ``0.0.0.0`` or ``[::]``, is every interface: not loopback)."""
    m = re.fullmatch(r"\w+/\[?([^\]]*?)\]?:\d+(?:[?#].*)?", endpoint)
    if m is None:
        return False
    host = m.group(1)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Findings:
    """What :func:`judge` found: ``refusals`` stop the start (unless insecure), ``warnings`` are logged."""

    refusals: tuple[str, ...]
    warnings: tuple[str, ...]


def _get(config: dict[str, Any], path: str) -> Any:
    value: Any = config
    for part in path.split("/"):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def _secret_files(config: dict[str, Any]) -> list[str]:
    tls = _get(config, "transport/link/tls") or {}
    files = [tls.get(k) for k in ("listen_private_key", "connect_private_key")]
    files.append(_get(config, "transport/auth/usrpwd/dictionary_file"))
    return [f for f in dict.fromkeys(files) if isinstance(f, str) and f]


def _certificate_name(path: str) -> str | None:
    """The common name of a PEM certificate (the identity mutual TLS gives this session), if it can be read."""
    try:
        from cryptography import x509
        from cryptography.x509.oid import NameOID

        cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
        names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        return str(names[0].value) if names else None
    except (OSError, ValueError, ImportError):
        return None


def identity(config: dict[str, Any]) -> str | None:
    """Who this session is to the nodes it reaches: its user name, else its certificate's common name."""
    user = _get(config, "transport/auth/usrpwd/user")
    if isinstance(user, str) and user:
        return user
    tls = _get(config, "transport/link/tls") or {}
    cert = tls.get("connect_certificate") or tls.get("listen_certificate")
    return _certificate_name(cert) if isinstance(cert, str) else None


def scope(config: dict[str, Any], user: str, prefix: str) -> set[str] | None:
    """The instruments whose keys the access rules let ``user`` publish results on (a service's scope), or
    ``None`` when the rules do not name ``user``."""
    acl = config.get("access_control") or {}
    names = {s.get("id") for s in acl.get("subjects") or []
             if user in (s.get("usernames") or []) + (s.get("cert_common_names") or [])}
    if not names:
        return None
    rules = {r["id"]: r for r in acl.get("rules") or [] if "id" in r}
    out: set[str] = set()
    for policy in acl.get("policies") or []:
        if names & set(policy.get("subjects") or []):
            for rule_id in policy.get("rules") or []:
                rule = rules.get(rule_id, {})
                if "put" not in (rule.get("messages") or []) or "ingress" not in (rule.get("flows") or []):
                    continue
                for key in rule.get("key_exprs") or []:
                    chunks = key.split("/")
                    if chunks[-1] != "result":
                        continue
                    if key == "**/result" or (len(chunks) >= 2 and chunks[-2] in ("*", "**")):
                        out.add("*")
                    elif "/".join(chunks[:-2]) in (prefix, "**"):
                        out.add(chunks[-2])
    return out


def judge(config: dict[str, Any], listen: Sequence[str], instruments: Sequence[str], prefix: str) -> Findings:
    """What a service with Zenoh configuration ``config`` (as :meth:`zenoh.Config.get_json` of the root gives it),
    listening on ``listen`` and serving ``instruments``, exposes: see the module's docstring."""
    beyond = [e for e in listen if not is_loopback(e)]
    found: list[str] = []
    acl = config.get("access_control") or {}
    if not acl.get("enabled"):
        found.append("no access control: anyone who reaches the service may command the instrument")
    clear = [e for e in beyond if e.split("/", 1)[0] not in ENCRYPTED]
    if clear:
        found.append(f"{', '.join(clear)} is not encrypted: targets, commands and any password handshake travel in "
                     "clear (listen on tls/…)")
    usrpwd = _get(config, "transport/auth/usrpwd") or {}
    dictionary = usrpwd.get("dictionary_file")
    example = isinstance(usrpwd.get("password"), str) and bool(EXAMPLE_SECRET.search(usrpwd["password"]))
    if isinstance(dictionary, str):
        try:
            example = example or bool(EXAMPLE_SECRET.search(Path(dictionary).read_text())) or \
                dictionary.endswith(".example.txt")
        except OSError:
            pass
    if example:
        found.append("the example credentials are in use (a 'change-me' password): anyone who has read this "
                     "repository knows them")
    for file in _secret_files(config):
        try:
            mode = Path(file).stat().st_mode
        except OSError:
            continue
        if mode & (stat.S_IRGRP | stat.S_IROTH):
            found.append(f"{file} holds secrets and others may read it (chmod 600 {file})")
    refusals = tuple(found) if beyond else ()
    warnings = () if beyond else tuple(found)
    me = identity(config)
    if me is not None:
        allowed = scope(config, me, prefix)
        if allowed is not None and "*" not in allowed and not set(instruments) <= allowed:
            refusals += (f"identity {me!r} may serve {', '.join(sorted(allowed)) or 'no instrument'} only, "
                         f"not {', '.join(i for i in instruments if i not in allowed)} (one identity per service "
                         "process, scoped to its instruments)",)
    return Findings(refusals, warnings)


def config_json(zenoh_config: Any) -> dict[str, Any]:
    """A :class:`zenoh.Config` as a dictionary (the whole configuration, Zenoh's defaults filled in)."""
    return dict(json.loads(str(zenoh_config)))
