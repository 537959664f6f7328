"""What the sweep tests share: a small spec, a run of it, and its per-trial outcomes."""

from __future__ import annotations

import csv
from pathlib import Path

from deploy.sweeps.chunks import SweepResult
from deploy.sweeps.spec import parse_spec
from deploy.sweeps.sweep import SweepConfig, run_sweep

# Six quick UNCAL trials (about 1 s each): two shipped instruments and one drawn instrument.
SMALL = """
[sweep]
name = "small"
trials = 2
seed = 3000

[[grid]]
name = "uncal"
policy = "uncal"
instrument = ["A", "B"]

[[grid]]
name = "drawn"
policy = "uncal"
distribution = { name = "lnd_1to2x", draws = 1, seed = 5 }
"""
SMALL_TRIALS = 6

# Columns that hold wall-clock times: the only ones allowed to differ between runs.
WALL = ("wall_s",)


def small_spec(base: Path | None = None, text: str = SMALL):
    return parse_spec(text, "small.toml", base=base)


def sweep(out: Path, text: str = SMALL, base: Path | None = None, **kw) -> SweepResult:
    kw.setdefault("workers", 1)
    kw.setdefault("chunk", 1)
    cfg = SweepConfig(spec=small_spec(base, text), out=out, progress=False, plot=False, **kw)
    return run_sweep(cfg)


def outcomes(out: Path) -> list[dict]:
    """The per-trial rows of a sweep folder without wall times, sorted by cell and seed."""
    with open(out / "trials.csv") as f:
        rows = [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(f)]
    return sorted(rows, key=lambda r: (r["cell_key"], int(r["seed"])))


def stored_seeds(out: Path) -> list[tuple[str, int]]:
    """(cell key, seed) of every trial stored in the folder's chunk files (duplicates kept)."""
    import json

    pairs = []
    for f in sorted((out / "trials").glob("*/*.json")):
        doc = json.loads(f.read_text())
        pairs += [(doc["cell_key"], int(r["seed"])) for r in doc["records"]]
    return pairs
