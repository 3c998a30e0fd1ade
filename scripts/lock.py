"""Write the project's locks, the exact version of every third-party package each use installs:

- ``requirements/service.txt``: what the service runs (pyproject's ``dependencies``; the image installs it);
- ``requirements/test.txt``: what ``make test`` and ``make lint`` install (the service's, then the ``train``
  and ``test`` extras: torch, stable-baselines3, pytest, ruff, mypy, ...), so that CI and a fresh clone run the
  same linters and test tools (``scripts/setup_venv.py`` installs the project under it as a constraint file).

A fresh virtual environment gets the requirements as pip resolves them today; their versions, frozen, are the
lock. Run it after changing ``dependencies`` or the extras in pyproject.toml (``tests/test_lock.py`` fails while
a lock and pyproject disagree):

    python scripts/lock.py                 # both
    python scripts/lock.py service         # one
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import tomllib
import venv
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
LOCKS = {"service": ROOT / "requirements" / "service.txt", "test": ROOT / "requirements" / "test.txt"}
WHAT = {"service": "The service's third-party packages, exact versions: what the image installs (Dockerfile)",
        "test": "The tests' and linters' third-party packages, exact versions: what `make test` and `make lint` "
                "install (scripts/setup_venv.py)"}
EXTRAS = {"service": (), "test": ("train", "test")}


def requirements(use: str) -> list[str]:
    """The project's requirements for ``use``: its dependencies, then those of its extras (the project's own
    extras, such as ``endo-ik[eval]`` inside ``train``, expanded: installing the project itself would build it
    into the source tree)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    own = canonicalize_name(project["name"])
    out, todo, seen = list(project["dependencies"]), list(EXTRAS[use]), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for text in project["optional-dependencies"][extra]:
            r = Requirement(text)
            if canonicalize_name(r.name) == own:
                todo.extend(r.extras)
            else:
                out.append(text)
    return out


def freeze(use: str) -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        env = Path(tmp) / "venv"
        venv.create(env, with_pip=True)
        python = str(env / "bin" / "python")
        subprocess.run([python, "-m", "pip", "install", "--quiet", *requirements(use)], check=True)
        frozen = subprocess.run([python, "-m", "pip", "freeze"], check=True, capture_output=True, text=True).stdout
    return sorted((line for line in frozen.splitlines() if line and not line.startswith("#")), key=str.lower)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("uses", nargs="*", metavar="USE", help=f"{' or '.join(LOCKS)} (default: both)")
    uses = parser.parse_args().uses or list(LOCKS)
    for use in uses:
        if use not in LOCKS:
            parser.error(f"{use!r}: not a lock (choose from {', '.join(LOCKS)})")
    for use in uses:
        pins = freeze(use)
        lock = LOCKS[use]
        lock.parent.mkdir(exist_ok=True)
        lock.write_text(f"# {WHAT[use]}.\n# Made by `python scripts/lock.py` from pyproject.toml; "
                        "tests/test_lock.py keeps them in step.\n" + "\n".join(pins) + "\n")
        print(f"wrote {lock.relative_to(ROOT)}: {len(pins)} packages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
