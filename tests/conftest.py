"""Fixtures shared by every test package: the repository root and the committed assets.

``tests/`` mirrors the packages (``tests/sim2d``, ``tests/collect``, ``tests/train``,
``tests/deploy``); put a new test next to the package it exercises.
"""

from __future__ import annotations

import contextlib
import io
import shutil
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


SMALL_STORE_HW = (12, 16)
"""Frame size (height, width) of the `small_store` fixture's synthetic episodes."""


@pytest.fixture(scope="session")
def small_store_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A demo store of synthetic episodes 0..4 (``collect.synthetic``); never modify it."""
    from collect.synthetic import write_synthetic

    path = tmp_path_factory.mktemp("small_store") / "demos"
    with contextlib.redirect_stdout(io.StringIO()):  # it prints a line per commit
        write_synthetic(str(path), 5, height=SMALL_STORE_HW[0], width=SMALL_STORE_HW[1])
    return path


@pytest.fixture
def small_store(tmp_path: Path, small_store_template: Path) -> Path:
    """A fresh copy of `small_store_template`, free to damage."""
    return Path(shutil.copytree(small_store_template, tmp_path / "demos"))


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
