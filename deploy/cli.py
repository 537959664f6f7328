"""``ivs-deploy``: evaluate policies in the simulator and serve the robot-PC daemon.

ivs-deploy eval --policy uncal --instrument A --trials 50 --seed 0 --json out.json
ivs-deploy eval --policy ivs --model ivs.onnx --instrument B --trials 30 --seed 7000
ivs-deploy serve --backend sim|dvrk --model ivs.onnx
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from .daemon import add_serve_args
from .eval import EvalConfig, evaluate, write_json


def _print_table(s: dict) -> None:
    rows = [
        ("policy", s["policy"]),
        ("instrument", s["instrument"]),
        ("trials", s["trials"]),
        (
            "pick success",
            f"{100 * s['pick_success_rate']:.1f} % ({s['picks_succeeded']}/{s['picks_attempted']})",
        ),
        (
            "place success",
            f"{100 * s['place_success_rate']:.1f} % "
            f"({s['places_succeeded']}/{s['places_attempted']})",
        ),
        (
            "transfer success",
            f"{100 * s['transfer_success_rate']:.1f} % "
            f"({s['transfers_succeeded']}/{s['transfers_attempted']})",
        ),
        ("mean transfer time", f"{s['mean_transfer_time_s']:.2f} s"),
        ("sim / wall time", f"{s['sim_time_s']:.0f} s / {s['wall_time_s']:.1f} s"),
    ]
    te = s.get("tip_error", {}).get("all")
    if te:
        rows.append(
            (
                "tip error after approach",
                f"mean {te['mean_mm']:.2f} mm, p95 {te['p95_mm']:.2f}, max {te['max_mm']:.2f}",
            )
        )
    for kind in ("pick", "place"):
        c = s.get(kind)
        if c:
            rows.append(
                (
                    f"{kind} correction",
                    f"{c['mean_updates']:.1f} updates, {c['mean_correction_time_s']:.2f} s, "
                    f"{c['mean_correction_distance_mm']:.2f} mm, {c['correction_timeouts']} timeouts",
                )
            )
    if "update_hz_max" in s:
        rows.append(("update_hz_max", f"{s['update_hz_max']:.1f} Hz"))
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


def cmd_eval(args: argparse.Namespace) -> int:
    extra = {}
    if args.omega is not None:
        extra["omega"] = args.omega
    if args.kappa is not None:
        extra["kappa"] = args.kappa
    cfg = EvalConfig(
        policy=args.policy,
        instrument=args.instrument,
        trials=args.trials,
        seed=args.seed,
        workers=args.workers,
        model=args.model,
        ensemble_size=args.ensemble_size,
        calibration=args.calibration,
        extra=extra,
    )
    if cfg.policy == "ivs" and not cfg.model:
        print("ivs-deploy: --policy ivs needs --model MODEL.onnx", file=sys.stderr)
        return 2
    if cfg.policy == "cal" and not cfg.calibration:
        print("ivs-deploy: --policy cal needs --calibration CAL.onnx", file=sys.stderr)
        return 2
    summary, _ = evaluate(cfg, progress=not args.quiet)
    _print_table(summary)
    if args.json:
        write_json(summary, args.json)
        print(f"wrote {args.json}")
    return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    ap = argparse.ArgumentParser(
        prog="ivs-deploy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("eval", help="run N peg-transfer trials in the simulator")
    e.add_argument("--policy", choices=["uncal", "ivs", "cal"], default="uncal")
    e.add_argument("--instrument", default="A", help="profile name (A, B, C, ideal) or TOML path")
    e.add_argument("--trials", type=int, default=10)
    e.add_argument("--seed", type=int, default=0, help="trial i uses seed + i")
    e.add_argument("--workers", type=int, default=0, help="processes (0 = all cores)")
    e.add_argument("--model", default=None, help="ONNX ensemble for --policy ivs")
    e.add_argument("--ensemble-size", type=int, default=None, help="use the first K members")
    e.add_argument("--omega", type=float, default=None, help="termination threshold override")
    e.add_argument("--kappa", type=int, default=None, help="members that must agree override")
    e.add_argument("--calibration", default=None, help="ONNX calibration model for --policy cal")
    e.add_argument("--json", type=Path, default=None, help="write the summary here")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_eval)
    add_serve_args(sub)
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"ivs-deploy: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
