"""Cross table of candidate instrument profiles: UNCAL and every CAL_X on every instrument.

A development tool for calibrating simulated instruments against the paper's Table 2. Given a
folder of profile TOMLs (one per instrument), it records calibration motion and fits CAL for
each, then evaluates UNCAL and CAL_X on every instrument over *development* seeds. The tip error
after the coarse approach is printed too (the brief's real instruments: mean 2.0-3.5 mm).

    python scripts/sweep_profiles.py --profiles sim2d/profiles --names A B C --trials 20

Only development seeds are accepted (below 50000; reporting seeds start at 60000).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from reproduce import PAPER_T2  # scripts/ is on sys.path when this runs as a script

# The paper's Table 2 by column name (IVS_A, the last column, is not part of a sweep).
PAPER = {
    inst: dict(zip(("UNCAL", "CAL_A", "CAL_B", "CAL_C"), row, strict=False))
    for inst, row in PAPER_T2.items()
}


def _calibrate(job: tuple[str, str, int, int]) -> tuple[str, dict]:
    profile, out, seed, steps = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from collect.fiducial import FiducialConfig, record, save
    from train.calibration import CalFitConfig, fit_calibration

    data = Path(out).with_suffix(".npz")
    save(record(FiducialConfig(instrument=profile, samples=1800, seed=seed), progress=False), data)
    report = fit_calibration(CalFitConfig(data=str(data), out=out, steps=steps), progress=False)
    return out, report


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--profiles", type=Path, required=True, help="folder with NAME.toml files")
    ap.add_argument("--names", nargs="+", default=["A", "B", "C"], help="profiles to sweep")
    ap.add_argument("--trials", type=int, default=20, help="trials per cell")
    ap.add_argument("--seed", type=int, default=3000, help="development seeds only")
    ap.add_argument("--cal-seed", type=int, default=4000, help="seed of the CAL motion")
    ap.add_argument("--steps", type=int, default=1500, help="CAL training steps")
    ap.add_argument(
        "--work", type=Path, default=None, help="scratch folder (default: profiles/_sweep)"
    )
    args = ap.parse_args()
    if args.seed >= 50000 or args.cal_seed >= 50000:
        raise SystemExit("sweep seeds must be development seeds (< 50000)")
    from deploy.sweeps.spec import Grid, SweepSpec
    from deploy.sweeps.sweep import SweepConfig, run_sweep

    work = args.work or args.profiles / "_sweep"
    work.mkdir(parents=True, exist_ok=True)
    paths = {n: str(args.profiles / f"{n}.toml") for n in args.names}
    t0 = time.perf_counter()
    jobs = [
        (paths[n], str(work / f"cal_{n}.onnx"), args.cal_seed + 10 * i, args.steps)
        for i, n in enumerate(args.names)
    ]
    cal_err = {}
    with ProcessPoolExecutor(2) as ex:
        for out, rep in ex.map(_calibrate, jobs):
            cal_err[Path(out).stem[4:]] = rep
    spec = SweepSpec(
        trials=args.trials,
        seed=args.seed,
        grids=(
            Grid("uncal", "uncal", instrument=tuple(paths.values())),
            Grid(
                "cal",
                "cal",
                instrument=tuple(paths.values()),
                calibration=tuple(str(work / f"cal_{n}.onnx") for n in args.names),
            ),
        ),
        name="profiles",
        base=Path.cwd(),
        path=__file__,
    )
    # Finished trials are kept in work/sweep: a rerun evaluates only what changed.
    result = run_sweep(SweepConfig(spec, work / "sweep", progress=False))
    name_of = {str(Path(p).resolve()): n for n, p in paths.items()}
    table: dict[str, dict] = {n: {} for n in args.names}
    for c in result.cells:
        col = "UNCAL" if c.cell.policy == "uncal" else "CAL_" + Path(c.cell.calibration).stem[4:]
        table[name_of[c.cell.instrument]][col] = c.summary
    cols = ["UNCAL"] + [f"CAL_{n}" for n in args.names]
    print(f"\n{args.trials} trials per cell, seeds {args.seed}+, {time.perf_counter() - t0:.0f} s")
    print("transfer % (paper)          " + "  ".join(f"{c:>14}" for c in cols))
    for inst, row in table.items():
        cells = []
        for c in cols:
            p = PAPER.get(inst, {}).get(c)
            cells.append(
                f"{100 * row[c]['transfer_success_rate']:6.1f} ({p if p is not None else '-':>4})"
            )
        te = row["UNCAL"]["tip_error"]["all"]
        print(
            f"{inst:>4} pick {100 * row['UNCAL']['pick_success_rate']:5.1f} "
            f"tip {te['mean_mm']:.2f}/{te['p95_mm']:.2f}  " + "  ".join(f"{c:>14}" for c in cells)
        )
    for n, rep in cal_err.items():
        print(f"CAL_{n}: {json.dumps({k: v for k, v in rep.items() if 'mm' in k})}")
    summary = {
        inst: {c: row[c]["transfer_success_rate"] for c in cols} for inst, row in table.items()
    }
    (work / "table.json").write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
