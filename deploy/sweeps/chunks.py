"""The unit a sweep engine runs, and what comes back.

``Chunk``: a few trials (seeds) of one cell, with the cell's key and the code digest the driver
planned with; ``run_chunk(chunk)`` runs it in this process (the local pool's workers and Ray's
tasks both call it) and returns the records ``deploy.sweeps.store.TrialStore`` keeps.
``CellResult`` / ``SweepResult`` are a finished sweep's results, which ``deploy.sweeps.tables``
writes out. ``code_digest()`` is the digest of the sources that run a trial (every ``.py`` file
of ``deploy`` and ``sim2d``): a worker with other code refuses to run.
"""

from __future__ import annotations

import functools
import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from deploy.sweeps.spec import Cell
from deploy.sweeps.store import plain
from deploy.trials.eval import EvalConfig, run_one_trial
from deploy.trials.trial import TrialResult


@dataclass(frozen=True)
class Chunk:
    """A few trials of one cell: the unit an engine runs."""

    key: str  # the cell's key
    cfg: EvalConfig
    seeds: tuple[int, ...]
    code: str  # the code digest the driver planned with (a worker refuses other code)


@dataclass
class CellResult:
    cell: Cell
    key: str
    summary: dict  # ivs-deploy eval's summary
    trials: list[TrialResult]
    records: list[dict]  # the stored trial records, in seed order
    ran: int  # trials run by this sweep (the others were found in the folder)


@dataclass
class SweepResult:
    cells: list[CellResult]
    trials_run: int
    trials_reused: int
    wall_s: float  # of the whole sweep, planning and writing included
    run_s: float  # of running the trials (engine start included)
    engine: str
    workers: int
    outputs: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "engine": self.engine,
            "workers": self.workers,
            "trials_run": self.trials_run,
            "trials_reused": self.trials_reused,
            "wall_s": self.wall_s,
            "run_s": self.run_s,
            "outputs": self.outputs,
            "cells": [
                {"label": c.cell.label, "key": c.key, "ran": c.ran, "axes": c.cell.axes(),
                 "trials": c.cell.trials, "seed": c.cell.seed,
                 "transfer": c.summary["intervals"]["transfer"]}
                for c in self.cells
            ],
        }  # fmt: skip


@functools.cache
def code_digest() -> str:
    """``sha256:<hex>`` over the sources that run a trial (every .py file of deploy and sim2d)."""
    import sim2d

    h = hashlib.sha256()
    for pkg in (Path(__file__).resolve().parents[1], Path(sim2d.__file__).resolve().parent):
        for f in sorted(pkg.rglob("*.py")):
            h.update(f"{pkg.name}/{f.relative_to(pkg)}\0".encode())
            h.update(f.read_bytes())
    return "sha256:" + h.hexdigest()


def run_chunk(chunk: Chunk) -> dict:
    """Run a chunk's trials here: ``{"key", "records"}`` (what :class:`TrialStore` stores)."""
    if chunk.code != code_digest():
        raise RuntimeError(
            f"this worker ({os.uname().nodename}) runs other code than the sweep's driver "
            f"({code_digest()[:19]} vs {chunk.code[:19]}): install the same ivs revision on "
            "every node"
        )
    records = []
    for seed in chunk.seeds:
        t0 = time.perf_counter()
        trial, probes = run_one_trial(chunk.cfg, seed)
        records.append(
            {"seed": seed, "trial": trial.to_dict(), "probes": probes,
             "wall_s": time.perf_counter() - t0}
        )  # fmt: skip
    return {"key": chunk.key, "records": plain(records)}
