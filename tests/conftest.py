"""Fixtures shared by every test package: the repository root and the committed assets.

``tests/`` mirrors the packages (``tests/sim2d``, ``tests/collect``, ``tests/train``,
``tests/deploy``); put a new test next to the package it exercises.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
ASSETS = Path(__file__).resolve().parent / "assets"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The checkout's root (where ``pyproject.toml`` is)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def assets_dir() -> Path:
    """``tests/assets``: the committed regression model and its crops digest."""
    return ASSETS


@pytest.fixture(autouse=True)
def _restore_logging():
    """A CLI run in-process configures root logging (level and handler); put it back after each
    test so that one test's configuration never writes into another's closed capture stream."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    for h in handlers:
        if h not in root.handlers:
            root.addHandler(h)
    root.setLevel(level)
