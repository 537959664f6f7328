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
