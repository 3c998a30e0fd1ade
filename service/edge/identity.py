"""Who a running service is, for ``endo-ik health --self``: a small JSON file that ``serve`` writes once ready.

A container's health check must ask the service of its own container, whatever endpoint that service
listens on and whatever else answers on the host's network (``--net=host``): the file names the service's
Zenoh session id and its listen endpoints, and the health check accepts an answer only from that session.
The file is written atomically when the service is ready and removed when it stops.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from service.edge.private_files import write_private

RUNTIME_FILE_ENV = "ENDO_IK_RUNTIME_FILE"  # where ``serve`` writes the file and ``health --self`` reads it
_WILDCARD = re.compile(r"^(tcp|udp|tls|quic|ws)/(0\.0\.0\.0|\[::\])(:\d+)")


def default_runtime_file() -> Path | None:
    """``$ENDO_IK_RUNTIME_FILE`` (the image sets it), or ``None``: no file."""
    return Path(os.environ[RUNTIME_FILE_ENV]) if os.environ.get(RUNTIME_FILE_ENV) else None


@dataclass(frozen=True)
class Identity:
    """:param zid: the service's Zenoh session id (hex). :param pid: its process id. :param prefix: the keys'
    prefix. :param instruments: the ids it serves. :param listen: the endpoints it listens on, as configured."""

    zid: str
    pid: int
    prefix: str
    instruments: tuple[str, ...]
    listen: tuple[str, ...]

    def loopback_endpoints(self) -> tuple[str, ...]:
        """The listen endpoints as a client on the same host reaches them (``0.0.0.0`` → ``127.0.0.1``)."""
        return tuple(_WILDCARD.sub(lambda m: f"{m[1]}/{'127.0.0.1' if m[2] == '0.0.0.0' else '[::1]'}{m[3]}", e)
                     for e in self.listen)

    def write(self, path: Path) -> None:
        """Write atomically (a reader never sees half a file), owner-only, never through a planted link
        (:func:`~service.edge.private_files.write_private`)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        write_private(path, json.dumps(asdict(self)))

    @classmethod
    def read(cls, path: Path) -> Identity:
        """:raises ValueError: when the file is missing or not a service's identity (the message says which)."""
        try:
            raw: Any = json.loads(path.read_text())
            return cls(str(raw["zid"]), int(raw["pid"]), str(raw["prefix"]), tuple(raw["instruments"]),
                       tuple(raw["listen"]))
        except OSError as err:
            raise ValueError(f"{path}: no running service has written it ({err.strerror or err})") from None
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{path}: not a service identity file ({err})") from None


