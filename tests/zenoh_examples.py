"""What the stock zenoh-python examples ``z_put.py``, ``z_get.py`` and ``z_sub.py`` do, call for call.

They live in the zenoh-python repository (``examples/``; not ours, not vendored). The README shows them
against the service; this module reproduces them with the same zenoh-python calls, so that the tests
(``tests/test_readme.py``, ``tests/test_any_client.py``) run the README's lines without a checkout of them:

- the options of their ``common.add_config_arguments`` (``-m/--mode``, ``-e/--connect``, ``-l/--listen``,
  ``--no-multicast-scouting``) and their own (``-k/--key``, ``-p/--payload``; ``-s/--selector``,
  ``-o/--timeout``), the configuration ``common.get_config_from_args`` makes from them;
- ``z_put``: ``session.put(key, payload)``, the payload a ``str``, no encoding given;
- ``z_get``: ``session.get(selector, target=BEST_MATCHING, payload=payload, timeout=timeout)``, a ``str`` payload
  (or none), each reply printed with ``payload.to_string()``;
- ``z_sub``: a subscriber printing each sample with ``payload.to_string()`` (a binary payload raises there).

Each returns the lines the stock example prints.
"""

from __future__ import annotations

import argparse
import json
import shlex
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import zenoh


def parse(tool: str, argv: Sequence[str]) -> argparse.Namespace:
    """The stock example's options (``tool``: z_put, z_get or z_sub) parsed from ``argv``."""
    p = argparse.ArgumentParser(prog=tool)
    p.add_argument("--mode", "-m", dest="mode", choices=["peer", "client"], type=str)
    p.add_argument("--connect", "-e", dest="connect", action="append", type=str)
    p.add_argument("--listen", "-l", dest="listen", action="append", type=str)
    p.add_argument("--config", "-c", dest="config", type=str)
    p.add_argument("--no-multicast-scouting", dest="no_multicast_scouting", default=False, action="store_true")
    if tool == "z_put":
        p.add_argument("--key", "-k", dest="key", default="demo/example/zenoh-python-put", type=str)
        p.add_argument("--payload", "-p", dest="payload", default="Put from Python!", type=str)
    elif tool == "z_get":
        p.add_argument("--selector", "-s", dest="selector", default="demo/example/**", type=str)
        p.add_argument("--payload", "-p", dest="payload", type=str)
        p.add_argument("--timeout", "-o", dest="timeout", default=10.0, type=float)
    elif tool == "z_sub":
        p.add_argument("--key", "-k", dest="key", default="demo/example/**", type=str)
    else:
        raise ValueError(f"not a stock example: {tool}")
    return p.parse_args(list(argv))


def config(args: argparse.Namespace) -> zenoh.Config:
    """As the examples' ``common.get_config_from_args``."""
    conf = zenoh.Config.from_file(args.config) if args.config is not None else zenoh.Config()
    if args.mode is not None:
        conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(False))
    return conf


def split(line: str) -> tuple[str, list[str]]:
    """A README line ``python z_put.py ARGS`` as ``("z_put", ARGS)``."""
    words = shlex.split(line.split("  #")[0])
    script = next(w for w in words if w.endswith(".py"))
    return script.rsplit("/", 1)[-1].removesuffix(".py"), words[words.index(script) + 1:]


def z_put(argv: Sequence[str]) -> list[str]:
    args = parse("z_put", argv)
    lines = ["Opening session..."]
    with zenoh.open(config(args)) as session:
        lines.append(f"Putting Data ('{args.key}': '{args.payload}')...")
        session.put(args.key, args.payload)
    return lines


def z_get(argv: Sequence[str]) -> list[str]:
    args = parse("z_get", argv)
    lines = ["Opening session..."]
    with zenoh.open(config(args)) as session:
        lines.append(f"Sending Query '{args.selector}'...")
        replies = session.get(args.selector, target=zenoh.QueryTarget.BEST_MATCHING, payload=args.payload,
                              timeout=args.timeout)
        for reply in replies:
            try:
                lines.append(f">> Received ('{reply.ok.key_expr}': '{reply.ok.payload.to_string()}')")
            except Exception:  # the stock example's bare except: an error reply
                lines.append(f">> Received (ERROR: '{reply.err.payload.to_string()}')")
    return lines


@contextmanager
def z_sub(argv: Sequence[str]) -> Iterator[list[str]]:
    """The subscriber while the block runs; yields its lines as they come (a payload that is not UTF-8 gives
    ``callback error …``, as zenoh-python prints for the stock listener's exception)."""
    args = parse("z_sub", argv)
    lines = ["Opening session..."]
    lock = threading.Lock()

    def listener(sample: zenoh.Sample) -> None:
        try:
            line = f">> [Subscriber] Received {sample.kind} ('{sample.key_expr}': '{sample.payload.to_string()}')"
        except Exception as err:
            line = f"callback error ({type(err).__name__}: {err})"
        with lock:
            lines.append(line)

    with zenoh.open(config(args)) as session:
        lines.append(f"Declaring Subscriber on '{args.key}'...")
        session.declare_subscriber(args.key, listener)
        lines.append("Press CTRL-C to quit...")
        yield lines


def run(line: str) -> list[str]:
    """A README line running ``z_put.py`` or ``z_get.py``: the lines it prints."""
    tool, argv = split(line)
    if tool == "z_put":
        return z_put(argv)
    if tool == "z_get":
        return z_get(argv)
    raise ValueError(f"{line!r}: z_sub runs until stopped: use z_sub() around the others")
