"""Fixtures of the collect tests."""

from __future__ import annotations

import contextlib
import io
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from store_sizes import SMALL_STORE_HW

from collect.store import DemoWriter
from collect.synthetic import commit_synthetic_episode, store_attrs


def _add_episodes(w: DemoWriter, n: int, height: int, width: int) -> None:
    for i in range(n):
        commit_synthetic_episode(w, i, height, width)


@pytest.fixture
def add_synthetic_episodes() -> Callable[[DemoWriter, int, int, int], None]:
    """``add(writer, n, height, width)``: commit ``n`` synthetic episodes to an open writer."""
    return _add_episodes


@pytest.fixture
def make_synthetic_store() -> Callable[[Path, int, int, int], Path]:
    """``make(path, n, height, width)``: a closed store of ``n`` synthetic episodes."""

    def make(path: Path, n: int, height: int, width: int) -> Path:
        with DemoWriter.open(path, attrs=store_attrs(width, height), durable=False) as w:
            _add_episodes(w, n, height, width)
        return path

    return make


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
