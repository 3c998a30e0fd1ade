"""The locks are current with pyproject.toml: requirements/service.txt (the image's exact versions) with its
dependencies, requirements/test.txt (what `make test` and `make lint` install: test tools and linters pinned, so
that CI and a fresh clone agree) with the dependencies and the train and test extras."""

from __future__ import annotations

import re
import sys
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from lock import requirements  # noqa: E402  (the lock script's own reading of pyproject: one definition)


def _lock(use: str) -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements" / f"{use}.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            m = re.fullmatch(r"([A-Za-z0-9_.-]+)==([^\s;]+)", line.strip())
            assert m, f"requirements/{use}.txt: not an exact pin: {line!r}"
            pins[canonicalize_name(m.group(1))] = m.group(2)
    return pins


def _dependencies(use: str) -> list[Requirement]:
    return [Requirement(r) for r in requirements(use)]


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


@pytest.mark.parametrize("use", ["service", "test"])
def test_every_requirement_is_pinned_inside_its_range(use):
    pins = _lock(use)
    for requirement in _dependencies(use):
        name = canonicalize_name(requirement.name)
        assert name in pins, f"{requirement.name}: in pyproject.toml, not in requirements/{use}.txt"
        assert requirement.specifier.contains(pins[name], prereleases=True), (
            f"{requirement.name}=={pins[name]} is outside pyproject.toml's {requirement.specifier}")


def test_the_service_lock_holds_what_the_dependencies_pull_in_and_nothing_else():
    assert set(_lock("service")) == _closure(_dependencies("service"))


def test_the_test_lock_holds_what_the_tests_need_and_nothing_else():
    installer = {"pip", "setuptools", "wheel"}  # the venv's own (pip freeze leaves them out)
    assert set(_lock("test")) == _closure(_dependencies("test")) - installer


def test_the_linters_and_test_tools_are_pinned():
    assert {"ruff", "mypy", "pytest", "torch"} <= set(_lock("test"))


def test_the_tests_run_the_versions_the_image_runs():
    service, test = _lock("service"), _lock("test")
    assert {name: test.get(name) for name in service} == service


def test_this_environment_is_the_test_lock():
    """What `make test` installed is what the lock says (a stale venv would lint and test with other tools)."""
    for name, pinned in _lock("test").items():
        assert distribution(name).version == pinned, f"{name}: installed {distribution(name).version}, locked {pinned}"


def test_no_training_or_test_package_is_in_the_service_lock():
    assert not {"torch", "stable-baselines3", "gymnasium", "pytest", "ruff", "mypy"} & set(_lock("service"))
