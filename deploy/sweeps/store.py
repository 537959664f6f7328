"""Where a sweep keeps finished trials: one small JSON file per finished chunk, never rewritten.

Layout under the sweep's output folder::

    trials/<cell key, 16 hex>/<first seed>-<last seed>.json   {"cell_key", "records": [...]}

A record is one trial: ``{"seed", "trial" (TrialResult.to_dict), "probes", "wall_s"}``. A
chunk file is written to a temporary name, flushed to disk and renamed, so a sweep killed at any
moment leaves only whole chunks; temporary leftovers are removed when the store is opened. Only
the process that holds the folder's lock (:func:`lock`) writes, so no trial is stored twice.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def plain(v: Any) -> Any:
    """``v`` with numpy scalars and arrays turned into Python numbers and lists (JSON-exact)."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return plain(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    return v


@contextlib.contextmanager
def lock(folder: Path) -> Iterator[None]:
    """Hold ``folder/.lock`` for the duration: a second sweep into the same folder is refused."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / ".lock", os.O_CREAT | os.O_RDWR, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{folder}: another sweep is writing into this folder") from None
        yield
    finally:
        os.close(fd)


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, fsync and rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class TrialStore:
    """The finished trials of a sweep folder, by cell key and seed."""

    def __init__(self, folder: Path) -> None:
        self.root = Path(folder) / "trials"
        self.root.mkdir(parents=True, exist_ok=True)
        for tmp in self.root.glob("*/.*.tmp-*"):  # a killed writer's half-written chunk
            tmp.unlink(missing_ok=True)

    def _dir(self, key: str) -> Path:
        return self.root / key[:16]

    def load(self, key: str) -> dict[int, dict]:
        """Every stored trial of the cell ``key``, by seed."""
        out: dict[int, dict] = {}
        for f in sorted(self._dir(key).glob("*.json")):
            doc = json.loads(f.read_text())
            if doc.get("cell_key") != key:  # a 16-hex prefix shared by another cell
                continue
            for rec in doc["records"]:
                out.setdefault(int(rec["seed"]), rec)
        return out

    def write(self, key: str, records: list[dict]) -> Path:
        """Store one finished chunk of the cell ``key``."""
        seeds = [int(r["seed"]) for r in records]
        path = self._dir(key) / f"{min(seeds)}-{max(seeds)}.json"
        atomic_write(path, json.dumps({"cell_key": key, "records": plain(records)}) + "\n")
        return path

    def chunk_files(self) -> list[Path]:
        return sorted(self.root.glob("*/*.json"))
