"""Set up the project's virtual environment for one use: ``service`` (what ``make serve`` needs) or ``test``
(what ``make test`` and ``make lint`` need). The Makefile's setup targets call this.

    python3 scripts/setup_venv.py .venv service   # the venv, and the project with its core dependencies only
    python3 scripts/setup_venv.py .venv test      # ... with the train and test extras, and Ajv (npm ci)

Each use installs the exact versions of its lock (``requirements/service.txt``, ``requirements/test.txt``; made
by ``scripts/lock.py``), so that CI and a fresh clone run the same tools. One venv, one install stamp per use
(``.venv/.installed-service``, ``.venv/.installed-test``), newer than ``pyproject.toml`` and the use's lock (and,
for tests, ``scripts/ajv/package-lock.json``) once done. Two setups started at once
(``make serve`` and ``make test`` on a fresh clone) do not race: each holds a lock on ``.venv.lock`` (beside the
venv) while it creates or installs, so the second waits for the first, then finds its part done or adds only
what it lacks. Standard library only: it runs before the venv exists.
"""

from __future__ import annotations

import argparse
import fcntl
import shutil
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Each use installs under its lock (scripts/lock.py): the exact versions CI and every fresh clone get, linters too.
INSTALLS = {
    "service": ["-e", ".", "-c", "requirements/service.txt"],  # the core dependencies: no extra, no torch
    # the tests train tiny models: torch (pinned), stable-baselines3, pytest, ruff, mypy, ...
    "test": ["-e", ".[train,test]", "-c", "requirements/test.txt"],
}
AJV = ROOT / "scripts" / "ajv"


def inputs(use: str) -> list[Path]:
    """The files whose change makes a stamp stale."""
    files = [ROOT / "pyproject.toml", ROOT / "requirements" / f"{use}.txt"]
    if use == "test":
        files.append(AJV / "package-lock.json")
    return files


def fresh(stamp: Path, use: str) -> bool:
    return stamp.exists() and all(stamp.stat().st_mtime >= f.stat().st_mtime for f in inputs(use))


def setup(env: Path, use: str) -> None:
    stamp = env / f".installed-{use}"
    lock_path = env.with_name(env.name + ".lock")
    with lock_path.open("w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"setup ({use}): waiting for another setup of {env} to finish...", file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)  # held until this setup is done (released when the file closes)
        if fresh(stamp, use):  # done meanwhile, by the setup this one waited for
            return
        python = env / "bin" / "python"
        if not python.exists():
            print(f"setup ({use}): creating {env}", file=sys.stderr, flush=True)
            venv.EnvBuilder(with_pip=True).create(env)
        print(f"setup ({use}): pip install {' '.join(INSTALLS[use])}", file=sys.stderr, flush=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", *INSTALLS[use]], cwd=ROOT, check=True)
        if use == "test":
            npm = shutil.which("npm")
            if npm is None:
                sys.exit("setup (test): npm not found: the schema check (tests/test_schemas.py) runs Ajv on node; "
                         "install node 18 or later with npm")
            print("setup (test): npm ci in scripts/ajv (Ajv, for tests/test_schemas.py)", file=sys.stderr, flush=True)
            subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--silent"], cwd=AJV, check=True)
        stamp.touch()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("venv", type=Path, help="the virtual environment's folder (.venv)")
    parser.add_argument("use", choices=sorted(INSTALLS))
    args = parser.parse_args()
    try:
        setup(args.venv if args.venv.is_absolute() else ROOT / args.venv, args.use)
    except subprocess.CalledProcessError as err:
        sys.exit(f"setup ({args.use}): {' '.join(map(str, err.cmd))} failed with exit code {err.returncode}")


if __name__ == "__main__":
    main()
