"""How a loader must refuse a bad file: ``refused_naming`` (one line naming the file and the field)
and ``refused_at_once`` (it raises, and soon: a FIFO, a device or a folder never blocks it)."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path

import pytest


def refused_naming(
    load: Callable[[Path], object], path: Path, field: str, error: type[Exception] = ValueError
) -> str:
    """Asserts ``load(path)`` raises ``error`` in one line naming ``path`` and ``field``; the line."""
    with pytest.raises(error) as e:
        load(path)
    msg = str(e.value)
    assert str(path) in msg and field in msg and "\n" not in msg, msg
    return msg


def refuses_field(
    load: Callable[[Path], object], path: Path, field: str, value: str,
    error: type[Exception] = ValueError,
) -> str:  # fmt: skip
    """Writes ``field = value`` (TOML) alone to ``path``; then as `refused_naming`."""
    path.write_text(f"{field} = {value}\n")
    return refused_naming(load, path, field, error)


def refused_at_once(
    load: Callable[[Path], object], path: Path, timeout: float = 3.0
) -> BaseException:
    """Runs ``load(path)`` on a thread; it must raise within ``timeout`` s. Returns what it raised."""
    out: dict = {}

    def run() -> None:
        try:
            load(path)
            out["result"] = "accepted"
        except Exception as e:  # noqa: BLE001 - the exception is what is checked
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive() and path.is_fifo():  # unblock a reader stuck on the FIFO, then fail
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        t.join(1.0)
        pytest.fail(f"reading {path} blocked on a FIFO")
    if t.is_alive():
        pytest.fail(f"still reading {path} after {timeout} s")
    assert "error" in out, f"{path} was accepted: {out}"
    return out["error"]
