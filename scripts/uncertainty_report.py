"""How well the model's safety signal predicts a failed correction, and what holding on it costs.

For every instrument, runs ``ivs-deploy eval --policy ivs`` twice on the same seeds: with
``--on-uncertain report`` (servo as usual, record the flag) to measure the precision and recall
of the flag at predicting a failed pick or place, and with ``--on-uncertain hold`` to count the
transfers the holds cost (report-mode successes minus hold-mode successes; a held subtask is a
failed one, so a flag on a subtask that would have succeeded costs a transfer).

Instruments: profile names or TOML paths, and/or instrument distributions (a shipped name such
as ``lnd_1to2x`` or a distribution TOML), of which ``--draws`` instruments are drawn with
``--draw-seed`` into a temporary folder.

    python scripts/uncertainty_report.py data/ivs_A_k4.onnx --instruments A B C lnd_1to2x \\
        --draws 8 --trials 20 --seed 60000 --json out/uncertainty_report.json

The model must carry the ``uncertainty`` metadata block (``ivs-train export`` writes it);
without it the flag is never raised and the report says so.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from deploy.policy.onnx_policy import OnnxEnsemble
from deploy.trials.eval import EvalConfig, evaluate

KINDS = ("pick", "place", "all")


def resolve_instruments(specs: list[str], draws: int, draw_seed: int, tmp: Path) -> list[str]:
    """Profile specs as given; each distribution replaced by ``draws`` drawn profile paths."""
    from sim2d.distribution import load_distribution, write_draws
    from sim2d.profile import ProfileError, load_profile

    out: list[str] = []
    for spec in specs:
        try:
            load_profile(spec)
            out.append(spec)
            continue
        except ProfileError as as_profile:
            try:
                dist = load_distribution(spec)
            except ProfileError as as_dist:
                raise SystemExit(
                    f"uncertainty_report: {spec}: neither a profile ({as_profile}) "
                    f"nor a distribution ({as_dist})"
                ) from None
        out += [str(p) for p in write_draws(dist, draw_seed, draws, tmp / dist.name)]
    return out


def _add(total: dict, u: dict) -> None:
    for kind in KINDS:
        t = total.setdefault(kind, {"corrections": 0, "flagged": 0, "failed": 0, "held": 0})
        t.setdefault("confusion", {"tp": 0, "fp": 0, "fn": 0, "tn": 0})
        for k in ("corrections", "flagged", "failed", "held"):
            t[k] += u[kind][k]
        for k in t["confusion"]:
            t["confusion"][k] += u[kind]["confusion"][k]


def _ratios(t: dict) -> dict:
    c = t["confusion"]
    t["precision"] = c["tp"] / (c["tp"] + c["fp"]) if c["tp"] + c["fp"] else None
    t["recall"] = c["tp"] / (c["tp"] + c["fn"]) if c["tp"] + c["fn"] else None
    return t


def _pct(v: float | None, unit: str = "") -> str:
    return "n/a" if v is None else f"{100 * v:.0f}{unit}"


def run(args: argparse.Namespace) -> dict:
    pol = OnnxEnsemble(args.model, members=args.ensemble_size, warmup=0)
    signal = pol.uncertainty_summary()
    rows, total_report, total_hold = [], {}, {}
    with tempfile.TemporaryDirectory(prefix="ivs-unc-") as tmp:
        instruments = resolve_instruments(args.instruments, args.draws, args.draw_seed, Path(tmp))
        for inst in instruments:
            res = {}
            for mode in ("report", "hold"):
                cfg = EvalConfig(
                    policy="ivs",
                    instrument=inst,
                    trials=args.trials,
                    seed=args.seed,
                    workers=args.workers,
                    model=str(args.model),
                    ensemble_size=args.ensemble_size,
                    on_uncertain=mode,
                    uncertain_ticks=args.uncertain_ticks,
                )
                s, _ = evaluate(cfg, progress=not args.no_progress)
                res[mode] = s
            rep, hold = res["report"], res["hold"]
            _add(total_report, rep["uncertainty"])
            _add(total_hold, hold["uncertainty"])
            rows.append(
                {
                    "instrument": Path(inst).stem,
                    "path": inst,
                    "report": {
                        "transfers": [rep["transfers_succeeded"], rep["transfers_attempted"]],
                        "uncertainty": rep["uncertainty"],
                    },
                    "hold": {
                        "transfers": [hold["transfers_succeeded"], hold["transfers_attempted"]],
                        "uncertainty": hold["uncertainty"],
                    },
                    "transfers_cost": rep["transfers_succeeded"] - hold["transfers_succeeded"],
                }
            )
    return {
        "model": str(args.model),
        "signal": signal,
        "trials": args.trials,
        "seeds": [args.seed, args.seed + args.trials - 1],
        "uncertain_ticks": args.uncertain_ticks,
        "instruments": rows,
        "total": {
            "report": {k: _ratios(v) for k, v in total_report.items()},
            "hold": {k: _ratios(v) for k, v in total_hold.items()},
            "transfers_cost": sum(r["transfers_cost"] for r in rows),
        },
    }


def format_report(out: dict) -> str:
    lines = [
        f"model {out['model']}; seeds {out['seeds'][0]}..{out['seeds'][1]}; "
        f"hold after {out['uncertain_ticks']} uncertain ticks",
    ]
    if out["signal"] is None:
        lines.append("the model carries no uncertainty thresholds: the flag is never raised")
    lines += [
        "",
        "| instrument | report: transfers | flagged / corrections | tp fp fn tn | precision % "
        "| recall % | hold: transfers | held | cost |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in out["instruments"]:
        u = r["report"]["uncertainty"]["all"]
        c = u["confusion"]
        lines.append(
            f"| {r['instrument']} | {r['report']['transfers'][0]}/{r['report']['transfers'][1]} "
            f"| {u['flagged']}/{u['corrections']} | {c['tp']} {c['fp']} {c['fn']} {c['tn']} "
            f"| {_pct(u['precision'])} | {_pct(u['recall'])} "
            f"| {r['hold']['transfers'][0]}/{r['hold']['transfers'][1]} "
            f"| {r['hold']['uncertainty']['all']['held']} | {r['transfers_cost']} |"
        )
    lines.append("")
    for kind in KINDS:
        t = out["total"]["report"].get(kind)
        if t:
            c = t["confusion"]
            lines.append(
                f"{kind}: flag predicts a failed correction with precision {_pct(t['precision'], ' %')}"
                f", recall {_pct(t['recall'], ' %')} (tp {c['tp']} fp {c['fp']} fn {c['fn']} "
                f"tn {c['tn']}; {t['failed']} failed of {t['corrections']})"
            )
    held = out["total"]["hold"].get("all", {}).get("held", 0)
    lines.append(
        f"hold mode: {held} corrections held; {out['total']['transfers_cost']} transfers lost"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("model", type=Path, help="ONNX ensemble with an uncertainty block")
    ap.add_argument(
        "--instruments",
        nargs="+",
        default=["A"],
        help="profile names/TOML paths and/or distribution names/TOML paths (default: A)",
    )
    ap.add_argument("--draws", type=int, default=4, help="instruments per distribution (default 4)")
    ap.add_argument("--draw-seed", type=int, default=0, help="seed of the draws (default 0)")
    ap.add_argument("--trials", type=int, default=10, help="trials per instrument (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="trial i uses seed + i (default 0)")
    ap.add_argument("--workers", type=int, default=0, help="processes (0 = all cores; default 0)")
    ap.add_argument("--ensemble-size", type=int, default=None, help="first K members (default all)")
    ap.add_argument(
        "--uncertain-ticks", type=int, default=3, help="uncertain ticks before a hold (default 3)"
    )
    ap.add_argument(
        "--json", type=Path, default=None, help="also write the result here (default none)"
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (default: bars)")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.draws < 1 or args.uncertain_ticks < 1:
        ap.error("--trials, --draws and --uncertain-ticks must be >= 1")
    out = run(args)
    if args.json:
        from deploy.core.conventions import write_json

        write_json(out, args.json)
    print(format_report(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
