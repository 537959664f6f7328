"""The main job on the simulator at a small budget: collect, train, export, evaluate IVS against
the uncalibrated baseline on instruments A, B and C, print the table.

    python scripts/demo.py [--out out/demo] [--reps 8] [--epochs 10] [--trials 10]

Small budgets make this a smoke run of the whole pipeline (under 10 minutes on 2 cores); the
paper-sized numbers come from `just collect-sim`, `just train`, `just export`, `just eval-ivs`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from reproduce import collect_demos  # scripts/ is on sys.path when this file runs

BIN = Path(sys.executable).parent


def run(*cmd: str) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    ap.add_argument("--reps", type=int, default=8, help="demos per peg and subtask")
    ap.add_argument("--epochs", type=int, default=10, help="training epochs")
    ap.add_argument("--trials", type=int, default=10, help="trials per instrument and policy")
    ap.add_argument("--seed", type=int, default=60000, help="first evaluation seed")
    ap.add_argument("--fresh", action="store_true", help="delete --out first")
    args = ap.parse_args()
    if args.fresh and args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    store, run_dir, model = args.out / "demos_A", args.out / "run", args.out / "ivs_A.onnx"
    run(
        str(BIN / "ivs-sim"),
        "snapshot",
        "--instrument",
        "A",
        "--seed",
        "0",
        "--out",
        str(args.out / "scene.png"),
    )
    collect_demos(args.out, reps=args.reps)  # the same step as reproduce.py's, smaller
    run(
        str(BIN / "ivs-train"),
        "fit",
        "--data",
        str(store),
        "--out",
        str(run_dir),
        "--ensemble",
        "4",
        "--epochs",
        str(args.epochs),
    )
    # Export with its defaults: the termination rule validated on development seeds (README).
    run(str(BIN / "ivs-train"), "export", "--run", str(run_dir), "--out", str(model))
    rows = []
    for inst in ("A", "B", "C"):
        res = {}
        for policy in ("uncal", "ivs"):
            js = args.out / f"{policy}_{inst}.json"
            cmd = [
                str(BIN / "ivs-deploy"),
                "eval",
                "--policy",
                policy,
                "--instrument",
                inst,
                "--trials",
                str(args.trials),
                "--seed",
                str(args.seed),
                "--json",
                str(js),
                "-q",  # logs off; the trials' progress bar stays (six evals take minutes)
            ]
            if policy == "ivs":
                cmd += ["--model", str(model)]
            run(*cmd)
            res[policy] = json.loads(js.read_text())
        rows.append((inst, res))
    print()
    print(
        f"IVS vs UNCAL, {args.trials} trials per cell, seeds {args.seed}..{args.seed + args.trials - 1}"
        f" (model trained on {args.reps * 24} demos of instrument A)"
    )
    print(
        f"{'instrument':<11}{'UNCAL':>10}{'IVS':>10}{'IVS pick':>10}{'IVS place':>11}"
        f"{'updates p/p':>13}"
    )
    for inst, r in rows:
        u, i = r["uncal"], r["ivs"]
        upd = "/".join(f"{i.get(k, {}).get('mean_updates', 0):.1f}" for k in ("pick", "place"))
        print(
            f"{inst:<11}{100 * u['transfer_success_rate']:>9.1f}%{100 * i['transfer_success_rate']:>9.1f}%"
            f"{100 * i['pick_success_rate']:>9.1f}%{100 * i['place_success_rate']:>10.1f}%{upd:>13}"
        )
    print()
    print(f"pictures: {args.out / 'scene.png'}, training curves in {run_dir}/")
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
