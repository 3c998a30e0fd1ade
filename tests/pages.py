"""The user's documentation as the tests read it: the README, then the guide pages of ``docs/`` it links.

The README says what a user needs first and links a page per subject (the service, recordings, instruments, goals,
deployment, security, guarantees, performance, architecture); the commands, examples and figures those pages show
are held to the same checks as the README's, wherever they stand.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
GUIDE = (README, *(ROOT / "docs" / f"{name}.md" for name in (
    "service", "recordings", "instruments", "goals", "deployment", "security", "guarantees", "performance",
    "architecture")))


def guide_text() -> str:
    """Every page of the guide, README first, one after another."""
    return "\n\n".join(page.read_text() for page in GUIDE)


def page_section(page: Path, heading: str) -> str:
    """The text of ``page`` under the heading that starts with ``heading`` (``## Who may command``), up to the
    next heading of its level or above."""
    level = heading.split(" ", 1)[0]
    text = page.read_text().split("\n" + heading, 1)[1]
    for mark in ["\n" + "#" * n + " " for n in range(1, len(level) + 1)]:
        text = text.split(mark, 1)[0]
    return text
