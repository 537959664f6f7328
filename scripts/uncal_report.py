"""Calibration report of the simulated instruments against the paper's uncalibrated baseline.

Runs UNCAL on A, B, C and ideal over reporting seeds, then measures how the tip error depends on
the direction of the last motion (the dead band shows on reversal). Writes out/uncal_report.md
and out/uncal_report.json.

    python scripts/uncal_report.py --trials 50 --seed 70000

Reporting seeds for UNCAL start at 70000 (50000-50049 are retired: they were looked at during
calibration).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from deploy.trials.eval import EvalConfig, evaluate

PAPER = {"A": 72.6, "B": 31.3, "C": 47.2, "ideal": None}
PAPER_PICK_A = 96.3


def direction_dependence(instrument: str, seed: int, n: int = 40) -> dict:
    """Tip error (mm, along x) after approaching random targets from the left vs the right."""
    from sim2d import PegWorld, Pose

    w = PegWorld(instrument, seed=seed, render=False)
    rng = np.random.default_rng(seed)
    errs: dict[str, list[float]] = {"from_left": [], "from_right": []}
    for _ in range(n):
        x, y = rng.uniform(15, 85), rng.uniform(10, 55)
        for side, dx in (("from_left", -10.0), ("from_right", 10.0)):
            w.robot.move_to(Pose(x + dx, y, 0.0))
            w.clock.sleep(2.0)
            w.robot.move_to(Pose(x, y, 0.0))
            w.clock.sleep(2.0)
            errs[side].append(float(w.judge.tip_error()[0]))
    out = {
        k: {"mean_x_mm": float(np.mean(v)), "std_x_mm": float(np.std(v))} for k, v in errs.items()
    }
    out["reversal_jump_mm"] = out["from_left"]["mean_x_mm"] - out["from_right"]["mean_x_mm"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=50, help="trials per instrument")
    ap.add_argument("--seed", type=int, default=70000, help="first reporting seed")
    ap.add_argument("--out", type=Path, default=Path("out"), help="folder for the report")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for inst in ("A", "B", "C", "ideal"):
        s, _ = evaluate(
            EvalConfig(policy="uncal", instrument=inst, trials=args.trials, seed=args.seed)
        )
        s["direction"] = direction_dependence(inst, args.seed)
        results[inst] = s
    lines = [
        f"# UNCAL calibration: {args.trials} trials per instrument, seeds {args.seed}.."
        f"{args.seed + args.trials - 1}",
        "",
        "| instrument | pick % | place % | transfers | transfer % | paper % | diff | time/transfer s "
        "| tip err mean / p95 / max mm | reversal jump mm |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for inst, s in results.items():
        te = s["tip_error"]["all"]
        paper = PAPER[inst]
        tr = 100 * s["transfer_success_rate"]
        lines.append(
            f"| {inst} | {100 * s['pick_success_rate']:.1f} | {100 * s['place_success_rate']:.1f} | "
            f"{s['transfers_succeeded']}/{s['transfers_attempted']} | {tr:.1f} | "
            f"{paper if paper is not None else '-'} | "
            f"{f'{tr - paper:+.1f}' if paper is not None else '-'} | {s['mean_transfer_time_s']:.2f} | "
            f"{te['mean_mm']:.2f} / {te['p95_mm']:.2f} / {te['max_mm']:.2f} | "
            f"{s['direction']['reversal_jump_mm']:.2f} |"
        )
    lines += ["", f"Paper, instrument A: pick {PAPER_PICK_A} %, place 75.7 %, 8.7 s per transfer."]
    text = "\n".join(lines) + "\n"
    (args.out / "uncal_report.md").write_text(text)
    (args.out / "uncal_report.json").write_text(json.dumps(results, indent=2))
    print(text)


if __name__ == "__main__":
    main()
