"""``within``: run a call that might block (a FIFO opened for reading, a deadlocked runtime) on a
thread of its own, so that a regression fails its test instead of hanging the suite."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

import pytest

T = TypeVar("T")


def within(fn: Callable[[], T], limit_s: float = 10.0, what: str = "the call") -> T:
    """``fn()``'s value (or what it raised), on a daemon thread; fails the test past ``limit_s``."""
    out: dict = {}

    def target() -> None:
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - re-raised on the test's thread
            out["error"] = e

    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(limit_s)
    if th.is_alive():
        pytest.fail(f"{what} did not return within {limit_s} s")
    if "error" in out:
        raise out["error"]
    return out["value"]
