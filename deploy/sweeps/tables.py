"""A sweep's tidy tables (one row per trial, one per cell; CSV and Parquet) and its plot.

Parquet needs pyarrow (``pip install 'ivs[ray]'`` or ``pip install pyarrow``); without it only
the CSV files are written, with a warning. The plot needs matplotlib.
"""

from __future__ import annotations

import csv
import io
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy.sweeps.store import atomic_write, plain
from deploy.trials.eval import trial_row

if TYPE_CHECKING:
    from deploy.sweeps.chunks import CellResult, SweepResult
    from deploy.sweeps.spec import SweepSpec

log = logging.getLogger(__name__)

KINDS = ("pick", "place", "transfer")


def trial_rows(c: CellResult) -> list[dict[str, Any]]:
    """One row per trial of the cell: its settings, seed, counts, times and failures."""
    rows = []
    for rec, t in zip(c.records, c.trials, strict=True):
        subs = [s for tr in t.transfers for s in tr.subtasks]
        r = trial_row(t)
        row = c.cell.axes() | {"cell_key": c.key, "trial": t.seed - c.cell.seed, "seed": t.seed}
        for kind in ("pick", "place"):
            mine = [s for s in subs if s.kind == kind]
            row[f"{kind}s_ok"] = sum(s.success for s in mine)
            row[f"{kind}s_attempted"] = len(mine)
        row |= {
            "transfers_ok": r["transfers_ok"],
            "transfers_attempted": r["transfers_attempted"],
            "sim_time_s": r["sim_time_s"],
            "wall_s": round(float(rec["wall_s"]), 3),
            "failures": "; ".join(r["failures"]),
        }
        rows.append(row)
    return rows


def cell_row(c: CellResult) -> dict[str, Any]:
    """One row per cell: its settings, the rates with 95 % intervals, times and corrections."""
    s = c.summary
    row = c.cell.axes() | {"cell_key": c.key, "trials": s["trials"], "seed": c.cell.seed}
    for kind in KINDS:
        iv = s["intervals"][kind]
        row |= {
            f"{kind}s_ok": iv["successes"],
            f"{kind}s_attempted": iv["n"],
            f"{kind}_rate": iv["rate"],
            f"{kind}_ci95_low": iv["ci95_low"],
            f"{kind}_ci95_high": iv["ci95_high"],
        }
    te = s.get("tip_error", {}).get("all", {})
    row |= {
        "mean_transfer_time_s": s["mean_transfer_time_s"],
        "tip_error_mean_mm": te.get("mean_mm"),
        "target_error_mean_mm": te.get("target_mean_mm"),
    }
    for kind in ("pick", "place"):
        k = s.get(kind, {})
        row |= {
            f"{kind}_mean_updates": k.get("mean_updates"),
            f"{kind}_mean_correction_s": k.get("mean_correction_time_s"),
            f"{kind}_mean_correction_mm": k.get("mean_correction_distance_mm"),
            f"{kind}_correction_timeouts": k.get("correction_timeouts"),
            f"{kind}_correction_settled": k.get("correction_settled"),
        }
    row |= {"sim_time_s": s["sim_time_s"], "wall_time_s": s["wall_time_s"], "ran": c.ran}
    return row


def write_table(rows: list[dict[str, Any]], stem: Path) -> list[Path]:
    """``stem.csv`` and, where pyarrow is installed, ``stem.parquet`` (both atomically)."""
    if not rows:
        return []
    cols = list(rows[0])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    csv_path = stem.with_suffix(".csv")
    atomic_write(csv_path, buf.getvalue())
    written = [csv_path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        log.warning("no pyarrow: wrote %s only (pip install pyarrow for Parquet)", csv_path)
        return written
    pq_path = stem.with_suffix(".parquet")
    tmp = pq_path.with_name(f".{pq_path.name}.tmp")
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    tmp.replace(pq_path)
    return [*written, pq_path]


def write_outputs(spec: SweepSpec, result: SweepResult, out: Path, plot: bool) -> dict[str, str]:
    """Write the tables, the full summaries and the plot; return what was written."""
    written: dict[str, str] = {}
    trials = [row for c in result.cells for row in trial_rows(c)]
    for name, rows in (("trials", trials), ("cells", [cell_row(c) for c in result.cells])):
        for p in write_table(rows, out / name):
            written[f"{name}{p.suffix}"] = str(p)
    summaries = {c.cell.label: c.summary for c in result.cells}
    atomic_write(out / "cells.json", json.dumps(plain(summaries), indent=2, sort_keys=True) + "\n")
    written["cells.json"] = str(out / "cells.json")
    if plot:
        try:
            from deploy.trials.plots import plot_sweep

            written["plot"] = str(plot_sweep(result.cells, out / "sweep.png", spec.name))
        except ImportError as e:
            log.warning("no plot: %s", e)
    return written
