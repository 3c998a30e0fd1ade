"""Write ``requirements/service.txt``: the exact version of every package the service runs (the image installs it).

A fresh virtual environment gets the project's dependencies (no extras) as pip resolves them today;
their versions, frozen, are the lock. Run it after changing ``dependencies`` in pyproject.toml;
``tests/test_lock.py`` fails while the lock and pyproject disagree.

    python scripts/lock_service.py
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import tomllib
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "service.txt"
HEADER = """\
# The service's third-party packages, exact versions: what the image installs (Dockerfile).
# Made by `python scripts/lock_service.py` from pyproject.toml's dependencies; tests/test_lock.py keeps them in step.
"""


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        env = Path(tmp) / "venv"
        venv.create(env, with_pip=True)
        python = str(env / "bin" / "python")
        # the dependencies alone: installing the project itself would build it in the source tree (build/)
        dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
        subprocess.run([python, "-m", "pip", "install", "--quiet", *dependencies], check=True)
        frozen = subprocess.run([python, "-m", "pip", "freeze"], check=True,
                                capture_output=True, text=True).stdout
    pins = sorted((line for line in frozen.splitlines() if line and not line.startswith("#")), key=str.lower)
    LOCK.parent.mkdir(exist_ok=True)
    LOCK.write_text(HEADER + "\n".join(pins) + "\n")
    print(f"wrote {LOCK.relative_to(ROOT)}: {len(pins)} packages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
