"""Reproduce the paper's four tables in the simulator, from an empty folder.

    python scripts/reproduce.py --out out/reproduce [--trials 50]

1. collect instrument A's 360 demonstrations (scripted supervisor) with the paper's protocol:
   each starts within 5 mm of its goal, in a disc (``ivs-collect sim``'s default is 12 mm with a
   quarter of the picks started across the block, the setting that generalises to instruments
   nobody tuned on, docs/WORLD.md; the reproduction keeps the paper's);
2. train and export the ensemble: k = 8 (the ablation uses its first 1, 2, 4, 8 members) and a
   separately trained k = 4 model (the IVS rows);
3. record calibration motion (1800 samples, the sim's ground truth as fiducials) and fit CAL for
   A, B and C;
4. evaluate the 19 cells on reporting seeds (REPORT_SEED + i, never used for tuning) as one
   ``ivs-deploy sweep`` (all cores, or a Ray cluster with ``--engine ray``);
5. time k-member inference (``scripts/bench_infer.py``) and write REPORT.md with each table
   beside the paper's, PNG plots, an image strip of one pick and one place correction, and a GIF
   of a full IVS trial (``scripts/reproduce_report.py`` renders them from this file's results).

Every step is skipped when its output exists, and the sweep keeps every finished trial, so an
interrupted run resumes (a changed model or changed code reruns the cells it affects). The same command on
the same seeds gives the same tables (wall times aside).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from reproduce_report import (  # scripts/ is on sys.path when this runs as a script
    INSTRUMENTS,
    PAPER_T2,  # noqa: F401 (scripts/sweep_profiles.py imports it from here)
    plots,
    strip_and_gif,
    write_report,
)

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
REPORT_SEED = 80000  # reporting seeds: 80000 .. 80000 + trials - 1
DEMO_SEED = 100
PAPER_START_RADIUS_MM = 5.0  # the paper: "a random position within 5 mm of the goal"
CAL_SEEDS = {"A": 11, "B": 12, "C": 13}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


PROGRESS = True  # progress bars of every step (on stderr); --no-progress turns them off


def run(*cmd: str) -> None:
    if not PROGRESS and cmd[1] in ("sim", "fit", "export", "fiducial", "calibrate", "eval"):
        cmd = (*cmd, "--no-progress")
    log("+ " + " ".join(cmd))
    subprocess.run(cmd, check=True)


# --- pipeline steps ----------------------------------------------------------------------------
def collect_demos(out: Path, reps: int = 15) -> Path:
    """Instrument A's demonstrations (``reps`` per peg and subtask, demo seed 100) in
    ``out/demos_A``; an existing complete store is kept, a partial one resumed."""
    store = out / "demos_A"
    if not (store / "meta").exists() or _episodes(store) < 24 * reps:
        run(
            str(BIN / "ivs-collect"),
            "sim",
            "--out",
            str(store),
            "--instrument",
            "A",
            "--reps",
            str(reps),
            "--seed",
            str(DEMO_SEED),
            "--start-radius",
            str(PAPER_START_RADIUS_MM),
            "--pick-across",
            "0",
        )
    return store


def _episodes(store: Path) -> int:
    from collect.store import DemoReader

    try:
        return len(DemoReader(store))
    except Exception:
        return 0


def fit_kappa(k: int) -> int:
    """``ivs-train fit``'s vote (kappa of its default k members) as the same fraction of k
    members, rounded up the way deploy scales it (3 of 4: k = 8 -> 6)."""
    from deploy.policy.onnx_policy import default_kappa
    from train.fit import FitConfig
    from train.model import ModelConfig

    return default_kappa(FitConfig.kappa, ModelConfig().members, k)


def train_models(out: Path, store: Path, epochs: int | None) -> dict[int, Path]:
    models = {}
    for k in (8, 4):
        model = out / f"ivs_A_k{k}.onnx"
        if not model.exists():
            cmd = [
                str(BIN / "ivs-train"),
                "fit",
                "--data",
                str(store),
                "--out",
                str(out / f"run_k{k}"),
                "--ensemble",
                str(k),
                "--seed",
                str(k),
            ]
            if epochs:
                cmd += ["--epochs", str(epochs)]
            run(*cmd)
            run(
                str(BIN / "ivs-train"),
                "export",
                "--run",
                str(out / f"run_k{k}"),
                "--out",
                str(model),
                "--kappa",
                str(fit_kappa(k)),
            )
        models[k] = model
    return models


def calibrate(out: Path) -> dict[str, Path]:
    cals = {}
    for inst, seed in CAL_SEEDS.items():
        data, model = out / f"cal_{inst}.npz", out / f"cal_{inst}.onnx"
        if not data.exists():
            run(
                str(BIN / "ivs-collect"),
                "fiducial",
                "--instrument",
                inst,
                "--samples",
                "1800",
                "--seed",
                str(seed),
                "--out",
                str(data),
            )
        if not model.exists():
            run(str(BIN / "ivs-train"), "calibrate", "--data", str(data), "--out", str(model))
        cals[inst] = model
    return cals


def paper_spec(models: dict[int, Path], cals: dict[str, Path], trials: int, seed: int):
    """The paper's 19 evaluation cells as a sweep: UNCAL, CAL_A/B/C and IVS_A (k = 4) on A, B
    and C, and the first k = 1, 2, 4, 8 members of the k = 8 model on A."""
    from deploy.sweeps.spec import Grid, SweepSpec

    grids = (
        Grid("uncal", "uncal", instrument=INSTRUMENTS),
        Grid("cal", "cal", instrument=INSTRUMENTS, calibration=tuple(str(cals[i]) for i in cals)),
        Grid("ivs4", "ivs", instrument=INSTRUMENTS, model=(str(models[4]),)),
        Grid("ivs8", "ivs", instrument=("A",), model=(str(models[8]),), ensemble_size=(1, 2, 4, 8)),
    )
    return SweepSpec(trials, seed, grids, name="reproduce", base=Path.cwd(), path=__file__)


def paper_cell(cell) -> tuple[tuple[str, str], str]:
    """A sweep cell's key in the report's tables, and the name of its JSON under cells/."""
    inst = cell.instrument
    if cell.grid == "uncal":
        return ("UNCAL", inst), f"uncal_{inst}"
    if cell.grid == "cal":
        cal = Path(cell.calibration).stem.removeprefix("cal_")
        return (f"CAL_{cal}", inst), f"cal{cal}_{inst}"
    if cell.grid == "ivs4":
        return ("IVS", inst), f"ivs4_{inst}"
    return (f"k{cell.ensemble_size}", inst), f"ivs8_k{cell.ensemble_size}_{inst}"


def evaluate_all(
    out: Path, trials: int, models: dict[int, Path], cals: dict[str, Path], engine: dict
) -> dict:
    """Every cell through ``ivs-deploy sweep`` (finished trials in ``out/sweep`` are reused),
    each cell's summary also written as ``out/cells/<name>.json``."""
    from deploy.sweeps.sweep import SweepConfig, run_sweep
    from deploy.trials.eval import write_json

    spec = paper_spec(models, cals, trials, REPORT_SEED)
    log(f"evaluating {len(spec.grids)} grids, {trials} trials per cell")
    r = run_sweep(SweepConfig(spec, out / "sweep", progress=PROGRESS, **engine))
    res: dict = {}
    for c in r.cells:
        key, name = paper_cell(c.cell)
        summary = dict(c.summary)
        summary["correction_distances_mm"] = {
            k: [
                s.correction["distance_mm"]
                for t in c.trials
                for tr in t.transfers
                for s in tr.subtasks
                if s.kind == k and s.correction
            ]
            for k in ("pick", "place")
        }
        write_json(summary, out / "cells" / f"{name}.json")
        res[key] = summary
    return res


def bench_infer(out: Path) -> dict[int, float]:
    """p99 latency (ms, one thread, onnxruntime, incl. preprocessing) per ensemble size."""
    path = out / "bench_infer.json"
    if not path.exists():
        run(
            sys.executable,
            str(ROOT / "scripts" / "bench_infer.py"),
            "--calls",
            "500",
            "--threads",
            "1",
            "--out",
            str(path),
        )
    data = json.loads(path.read_text())
    return {
        r["k"]: r["p99_ms"]
        for r in data["results"]
        if r["backend"] == "onnxruntime" and r["threads"] == 1
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/reproduce"), help="output folder")
    ap.add_argument("--trials", type=int, default=50, help="trials per evaluation cell")
    ap.add_argument("--epochs", type=int, default=None, help="override training epochs")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    ap.add_argument("--engine", choices=["local", "ray"], default="local", help="sweep engine")
    ap.add_argument("--address", default=None, help="ray: cluster address (see docs/SWEEP.md)")
    ap.add_argument("--workers", type=int, default=0, help="parallel chunks (0 = all cores)")
    args = ap.parse_args()
    global PROGRESS
    PROGRESS = not args.no_progress
    out = args.out
    (out / "cells").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    store = collect_demos(out)
    models = train_models(out, store, args.epochs)
    cals = calibrate(out)
    cal_reports = {}
    import onnx

    for inst, path in cals.items():
        meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        cal_reports[inst] = json.loads(meta["ivs_cal"])["report"]
    engine = {"engine": args.engine, "address": args.address, "workers": args.workers}
    res = evaluate_all(out, args.trials, models, cals, engine)
    plots(out, res)
    strip_and_gif(out, models[4], REPORT_SEED + 999)
    elapsed = time.perf_counter() - t0  # the report's invocation time stops before the bench
    bench = bench_infer(out)
    text = write_report(out, res, args.trials, cal_reports, elapsed, seed=REPORT_SEED, bench=bench)
    (out / "REPORT.md").write_text(text)
    flat = {f"{k[0]}@{k[1]}": v for k, v in res.items()}
    (out / "results.json").write_text(json.dumps(flat, indent=2))
    print(text)
    log(f"done in {(time.perf_counter() - t0) / 60:.1f} min; report: {out / 'REPORT.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
