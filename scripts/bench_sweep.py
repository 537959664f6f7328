"""Wall time of the paper's evaluation grid through ``ivs-deploy sweep``, engine by engine.

    python scripts/bench_sweep.py --models out/reproduce --trials 10
    python scripts/bench_sweep.py --compare out/reproduce/sweep out/reproduce_ray/sweep

Runs reproduce's 19 cells (UNCAL, CAL_A/B/C and IVS_A k = 4 on A, B, C; k = 1, 2, 4, 8 on A)
with ``--trials`` trials each, once per ``--runs`` entry (``engine:workers``), each into a fresh
folder so nothing is reused, on development seeds. Prints, per run, the wall time (engine start
included), the cost per 1000 trials, Ray's overhead against the local engine with as many
workers, and the speed-up of the local engine from 1 to 2 workers; checks that every run gave
the same per-trial outcomes. The machine's load average is printed too: other jobs sharing the
cores slow every run.

``--compare`` reads finished sweep folders of one spec instead (say the reproduction's, run once
with each engine): each one's wall time from its ``sweep.json`` and whether its per-trial
outcomes equal the first folder's.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from reproduce import paper_spec  # scripts/ is on sys.path when this runs as a script

from deploy.sweeps.sweep import SweepConfig, run_sweep

WALL_COLUMNS = ("wall_s",)


def _outcomes(folder: Path) -> list[dict]:
    with open(folder / "trials.csv") as f:
        rows = [{k: v for k, v in r.items() if k not in WALL_COLUMNS} for r in csv.DictReader(f)]
    return sorted(rows, key=lambda r: (r["cell_key"], int(r["seed"])))


def compare(folders: list[Path]) -> int:
    """Wall time (from each ``sweep.json``) and per-trial outcomes of finished sweep folders
    of one spec run by different engines, the first folder being the reference."""
    runs = []
    for f in folders:
        manifest = json.loads((f / "sweep.json").read_text())
        runs.append((f, manifest, _outcomes(f)))
    ref_wall, ref_rows = runs[0][1]["wall_s"], runs[0][2]
    print(f"{'folder':<34} {'engine':>7} {'workers':>7} {'trials':>6} {'wall s':>8} "
          f"{'min/1000':>9} {'vs first':>9}  same outcomes")  # fmt: skip
    same_all = True
    for f, m, rows in runs:
        n, wall = len(rows), m["wall_s"]
        same = rows == ref_rows
        same_all &= same
        print(f"{str(f):<34} {m.get('engine', '?'):>7} {m.get('workers', '?')!s:>7} {n:>6} "
              f"{wall:>8.1f} {wall / n * 1000 / 60:>9.1f} {wall / ref_wall - 1:>+9.1%}  {same}")  # fmt: skip
    return 0 if same_all else 1


def main() -> int:
    if len(sys.argv) > 2 and sys.argv[1] == "--compare":
        return compare([Path(p) for p in sys.argv[2:]])
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--models", type=Path, default=Path("out/reproduce"), help="reproduce's out")
    ap.add_argument("--trials", type=int, default=10, help="trials per cell (the paper: 50)")
    ap.add_argument("--seed", type=int, default=30000, help="first trial seed (development)")
    ap.add_argument("--chunk", type=int, default=5, help="trials per task")
    ap.add_argument(
        "--runs", nargs="+", default=["local:2", "ray:2", "local:1"], help="engine:workers"
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()
    if args.seed >= 50000:
        raise SystemExit("--seed: benchmarks run on development seeds (< 50000)")
    m = args.models
    models = {k: m / f"ivs_A_k{k}.onnx" for k in (4, 8)}
    cals = {i: m / f"cal_{i}.onnx" for i in ("A", "B", "C")}
    spec = paper_spec(models, cals, args.trials, args.seed)
    results = []
    reference = None
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        for i, run in enumerate(args.runs):
            engine, workers = run.split(":")
            out = Path(tmp) / f"{i}_{engine}_{workers}"  # a fresh folder: nothing is reused
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            cfg = SweepConfig(
                spec, out, engine=engine, workers=int(workers), chunk=args.chunk, plot=False
            )
            r = run_sweep(cfg)
            wall = time.perf_counter() - t0
            rows = _outcomes(out)
            reference = reference or rows
            results.append(
                {
                    "run": run,
                    "trials": r.trials_run,
                    "wall_s": wall,
                    "min_per_1000_trials": wall / r.trials_run * 1000 / 60,
                    "load_before": load0,
                    "load_after": os.getloadavg()[0],
                    "same_outcomes": rows == reference,
                }
            )
            print(json.dumps(results[-1]), file=sys.stderr)
    by = {x["run"]: x for x in results}
    cells = len({x["cell_key"] for x in reference})
    print(f"\n{cells} cells x {args.trials} trials, chunk {args.chunk}, on {os.cpu_count()} cores")
    print(f"{'run':<10} {'trials':>6} {'wall s':>8} {'min/1000':>9} {'load':>10}  same")
    for x in results:
        load = f"{x['load_before']:.1f}-{x['load_after']:.1f}"
        print(
            f"{x['run']:<10} {x['trials']:>6} {x['wall_s']:>8.1f} "
            f"{x['min_per_1000_trials']:>9.1f} {load:>10}  {x['same_outcomes']}"
        )
    for x in results:
        engine, workers = x["run"].split(":")
        local = by.get(f"local:{workers}")
        if engine == "ray" and local:
            print(f"ray overhead at {workers} workers: {x['wall_s'] / local['wall_s'] - 1:+.1%}")
    if "local:1" in by and "local:2" in by:
        print(
            f"local speed-up 1 -> 2 workers: {by['local:1']['wall_s'] / by['local:2']['wall_s']:.2f}x"
        )
    if args.json:
        args.json.write_text(json.dumps({"trials": args.trials, "runs": results}, indent=2) + "\n")
    return 0 if all(x["same_outcomes"] for x in results) else 1


if __name__ == "__main__":
    sys.exit(main())
