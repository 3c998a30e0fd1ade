"""requirements/service.txt, the image's exact versions, is current with pyproject.toml's dependencies."""

from __future__ import annotations

import re
import tomllib
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


def _lock() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements" / "service.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            m = re.fullmatch(r"([A-Za-z0-9_.-]+)==([^\s;]+)", line.strip())
            assert m, f"requirements/service.txt: not an exact pin: {line!r}"
            pins[canonicalize_name(m.group(1))] = m.group(2)
    return pins


def _dependencies() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in project["dependencies"]]


def _closure(requirements: list[Requirement]) -> set[str]:
    """Every distribution the requirements pull in, by the installed packages' own metadata (no extras)."""
    env = {**default_environment(), "extra": ""}
    seen: set[str] = set()
    todo = [r for r in requirements if r.marker is None or r.marker.evaluate(env)]
    while todo:
        name = canonicalize_name(todo.pop().name)
        if name in seen:
            continue
        seen.add(name)
        try:
            requires = distribution(name).requires or []
        except PackageNotFoundError:
            continue  # not installed here: the name still counts, its own requirements cannot be read
        for text in requires:
            r = Requirement(text)
            if r.marker is None or r.marker.evaluate(env):
                todo.append(r)
    return seen


def test_every_dependency_is_pinned_inside_its_range():
    pins = _lock()
    for requirement in _dependencies():
        name = canonicalize_name(requirement.name)
        assert name in pins, f"{requirement.name}: in pyproject.toml, not in requirements/service.txt"
        assert requirement.specifier.contains(pins[name], prereleases=True), (
            f"{requirement.name}=={pins[name]} is outside pyproject.toml's {requirement.specifier}")


def test_the_lock_holds_what_the_dependencies_pull_in_and_nothing_else():
    assert set(_lock()) == _closure(_dependencies())


def test_no_training_or_test_package_is_in_the_service_lock():
    assert not {"torch", "stable-baselines3", "gymnasium", "pytest"} & set(_lock())
