"""``ivs-deploy sweep``: the flags of the subcommand and its human table (docs/SWEEP.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.core import conventions as cc
from deploy.sweeps.chunks import SweepResult
from deploy.sweeps.spec import load_spec
from deploy.sweeps.sweep import ENGINES, SweepConfig, run_sweep
from deploy.trials.stats import format_rate


def format_sweep(r: SweepResult) -> str:
    """One line per cell (transfer success, trials run / found), then the totals."""
    rows = []
    for c in r.cells:
        s = c.summary
        rate = format_rate(s["transfers_succeeded"], s["transfers_attempted"])
        rows.append((c.cell.label, f"{rate}  [{c.ran} run, {s['trials'] - c.ran} found]"))
    n = r.trials_run
    per_k = f", {1000 * r.run_s / n / 60:.1f} min per 1000 trials" if n else ""
    rows += [
        ("trials", f"{n} run, {r.trials_reused} found in the folder"),
        ("engine", f"{r.engine}, {r.workers} workers, {r.run_s:.1f} s running{per_k}"),
    ]
    rows += [(k, v) for k, v in r.outputs.items()]
    return cc.table(rows)


def cmd_sweep(a: argparse.Namespace) -> int:
    if a.address is not None and a.engine != "ray":
        raise cc.UsageError("--address needs --engine ray")
    if a.workers < 0 or a.chunk < 1:
        raise cc.UsageError("--workers must be >= 0 and --chunk >= 1")
    cc.check_out(a.json, "--json")
    cc.check_out_dir(a.out, "--out", ours=(".lock", "trials", "sweep.json"), what="a sweep")
    spec = load_spec(a.spec)
    if a.engine == "ray":
        from deploy.sweeps.ray_engine import import_ray

        import_ray()  # no Ray: say so now, not after planning
    cfg = SweepConfig(
        spec=spec,
        out=a.out,
        engine=a.engine,
        address=a.address,
        workers=a.workers,
        chunk=a.chunk,
        progress=not a.no_progress,
        plot=not a.no_plot,
    )
    r = run_sweep(cfg)
    cc.emit(r.to_dict(), a.json, lambda: format_sweep(r))
    return 0


def add_sweep_args(sub) -> None:
    """Add the ``sweep`` subcommand to ``ivs-deploy``'s subparsers."""
    s = sub.add_parser("sweep", help="run a grid of eval cells from a TOML spec, resumably")
    s.add_argument("spec", type=Path, help="sweep spec TOML (docs/SWEEP.md)")
    s.add_argument("--out", type=Path, required=True, help="sweep folder (resumed if it exists)")
    s.add_argument("--engine", choices=ENGINES, default="local", help="where trials run")
    s.add_argument(
        "--address", default=None,
        help="ray: cluster address (auto = the `ray start` cluster on this machine; "
        "unset = a private Ray instance here)",
    )  # fmt: skip
    s.add_argument(
        "--workers", type=int, default=0, help="chunks at once (0 = all cores / cluster CPUs)"
    )
    s.add_argument("--chunk", type=int, default=5, help="trials per task")
    s.add_argument("--no-plot", action="store_true", help="do not draw sweep.png")
    cc.add_json(s, "the run's manifest (cells, keys, trials run, outputs)")
    cc.add_no_progress(s)
    s.set_defaults(func=cmd_sweep, resumable=True)  # Ctrl-C says: rerun to resume
