"""Docs that stay true: every dotted name and every repository path the docstrings, comments and docs give resolves.

A dotted name in backticks or a Sphinx role (``:func:`service.core.policy_step.step```, ```service.edge.wire```)
must import and have each attribute it names; a path of the repository (``service/edge/node.py``,
``docs/results/teleop/teleop.md``) must exist. Reorganisations left names of modules that had moved (twenty of
them, such as service.formulation, service.fused and service.solver) before this test.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOTTED = re.compile(r"[`~]((?:service|training|schemas)(?:\.[A-Za-z_]\w*)+)")
PATH = re.compile(r"((?:service|training|schemas|scripts|tests|docs|config|recordings|requirements|experiments)/"
                  r"[\w/.-]*\w"
                  r"\.(?:py|json5|json|md|onnx|txt|mcap|png))")
EXAMPLES = ("recordings/x.mcap",)  # a made-up file in messages about a failing recording
FILE_NAMES = ("json5", "json", "py", "md", "txt", "onnx", "mcap", "pem")  # `service.json5` names a file


def _texts() -> list[Path]:
    files = [*ROOT.glob("service/**/*.py"), *ROOT.glob("training/**/*.py"), *ROOT.glob("scripts/*.py"),
             *ROOT.glob("experiments/*.py"), *ROOT.glob("tests/*.py"), *ROOT.glob("docs/*.md"), ROOT / "README.md",
             ROOT / "experiments" / "README.md", ROOT / "pyproject.toml", ROOT / "Makefile", ROOT / "Dockerfile"]
    return [f for f in files if "node_modules" not in f.parts]


def _resolves(ref: str) -> bool:
    parts = ref.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def test_every_dotted_name_in_the_docs_and_docstrings_resolves():
    stale = [f"{f.relative_to(ROOT)}:{n}: {m.group(1)}" for f in _texts()
             for n, line in enumerate(f.read_text().splitlines(), 1) for m in DOTTED.finditer(line)
             if m.group(1).rsplit(".", 1)[-1] not in FILE_NAMES and not _resolves(m.group(1).rstrip("."))]
    assert not stale, "\n".join(stale)


def test_every_repository_path_in_the_docs_and_docstrings_exists():
    missing = [f"{f.relative_to(ROOT)}:{n}: {m.group(1)}" for f in _texts()
               for n, line in enumerate(f.read_text().splitlines(), 1) for m in PATH.finditer(line)
               if "*" not in m.group(1) and m.group(1) not in EXAMPLES and not (ROOT / m.group(1)).exists()]
    assert not missing, "\n".join(missing)


LINK = re.compile(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)")


def _anchors(page: Path) -> set[str]:
    """The anchors GitHub makes of a page's headings: lower case, punctuation but ``-`` and ``_`` dropped, spaces
    as ``-``."""
    headings = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", page.read_text(), flags=re.S), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


def test_every_relative_link_of_the_markdown_resolves():
    """A moved file or section leaves no dead link behind: every relative link of the README, docs/ (results
    too) and experiments/ names a file or folder that exists, and a link to a heading of a page names one the
    page has."""
    pages = [ROOT / "README.md", *ROOT.glob("docs/**/*.md"), *ROOT.glob("experiments/**/*.md")]
    dead = []
    for page in pages:
        for n, line in enumerate(page.read_text().splitlines(), 1):
            for m in LINK.finditer(line):
                target, anchor = m.group(1), m.group(2)
                if "://" in target or (not target and not anchor):
                    continue
                path = page.parent / target if target else page
                if not path.exists() or (anchor and path.suffix == ".md" and anchor not in _anchors(path)):
                    dead.append(f"{page.relative_to(ROOT)}:{n}: {target}#{anchor or ''}")
    assert pages and not dead, "\n".join(dead)
