"""Fixtures of the deploy tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from sweep_helpers import SMALL_TRIALS, sweep


@pytest.fixture(scope="session")
def sweep_local_run(tmp_path_factory) -> Path:
    """The small sweep spec (``sweep_helpers.SMALL``) run once on the local engine, in this
    process: the reference the other engines and the resumed runs are held to."""
    out = tmp_path_factory.mktemp("sweep_local")
    r = sweep(out)
    assert r.trials_run == SMALL_TRIALS and r.trials_reused == 0
    return out
