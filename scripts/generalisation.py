"""IVS on instruments nobody tuned on: draws from an instrument distribution, UNCAL and IVS on each.

    python scripts/generalisation.py --model data/ivs_A_k4.onnx [--distribution shipped_1to2x]
        [--n 20] [--draw-seed 61000] [--trials 10] [--seed 62000] [--out out/generalisation]
        [--hardest-of N --screen-trials 3 --screen-seed 25000]

Draws ``n`` instruments (``sim2d.distribution``; draw i of a seed is fixed, so the table names
each instrument by seed and index and anyone can draw it again), runs UNCAL and IVS on each for
``trials`` trials (trial j on seed ``seed + j``), and writes ``generalisation.md`` (the table),
``generalisation.json`` and ``generalisation.png`` (transfer success against the instrument's
UNCAL tip error after approach). When the model carries the safety signal, the table also gives
its precision and recall at predicting a failed pick or place (``--on-uncertain report``: the
servo runs as usual and only records the flag). Draw and trial seeds here are reporting seeds:
tune on others.

``--hardest-of N`` builds a hard development set instead of a plain draw: it draws ``N``
instruments, measures each one's UNCAL tip error over ``--screen-trials`` trials from
``--screen-seed``, and keeps the ``n`` with the largest mean (ties by draw index), so a set of
the instruments with the largest errors can be drawn again from three numbers
(docs/WORLD.md uses ``--draw-seed 7 --hardest-of 80 --n 12``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from deploy.policy.servo import ServoConfig
from deploy.trials.eval import EvalConfig, evaluate
from sim2d.distribution import load_distribution, write_draws
from sim2d.profile import load_profile


def servo_overrides(args: argparse.Namespace) -> dict:
    """The servo limits given on the command line (the servo's defaults otherwise)."""
    pairs = (
        ("radius_mm", args.servo_radius),
        ("time_limit_s", args.time_limit),
        ("settle_s", args.settle),
        ("reapproach_mm", args.reapproach),
    )
    return {k: v for k, v in pairs if v is not None}


def servo_settings(args: argparse.Namespace) -> dict:
    """The servo limits this run used: the defaults with the command line's overrides."""
    keys = ("radius_mm", "time_limit_s", "settle_s", "reapproach_mm")
    base = {k: getattr(ServoConfig, k) for k in keys}
    return base | servo_overrides(args)


def hardest(paths: list[Path], n: int, trials: int, seed: int, progress: bool = True) -> list[Path]:
    """The ``n`` of ``paths`` with the largest UNCAL tip error after approach (mean over
    ``trials`` trials from ``seed``), in draw order."""
    errors = []
    for path in tqdm(paths, desc="screening", unit="inst", disable=not progress):
        cfg = EvalConfig(policy="uncal", instrument=str(path), trials=trials, seed=seed)
        s, _ = evaluate(cfg, progress=False)
        errors.append(s["tip_error"]["all"]["mean_mm"])
    order = sorted(range(len(paths)), key=lambda i: (-errors[i], i))[:n]
    return [paths[i] for i in sorted(order)]


def run(args: argparse.Namespace) -> list[dict]:
    dist = load_distribution(args.distribution)
    drawn = max(args.n, args.hardest_of or 0)
    paths = write_draws(dist, args.draw_seed, drawn, args.out / "instruments")
    if args.hardest_of:
        paths = hardest(
            paths, args.n, args.screen_trials, args.screen_seed, progress=not args.no_progress
        )
    rows = []
    for path in tqdm(paths, desc="instruments", unit="inst", disable=args.no_progress):
        drawn_as = load_profile(path).description.partition(": ")[2] or "-"
        row: dict = {"instrument": path.stem, "profile": str(path), "drawn_as": drawn_as}
        for policy in ("uncal", "ivs"):
            cfg = EvalConfig(
                policy=policy,
                instrument=str(path),
                trials=args.trials,
                seed=args.seed,
                model=args.model if policy == "ivs" else None,
                extra=servo_overrides(args) if policy == "ivs" else {},
            )
            s, _ = evaluate(cfg, progress=False)
            row[policy] = {
                "transfer": s["transfer_success_rate"],
                "pick_rate": s["pick_success_rate"],
                "place_rate": s["place_success_rate"],
                "transfers": f"{s['transfers_succeeded']}/{s['transfers_attempted']}",
                "tip_error_mm": s["tip_error"]["all"]["mean_mm"],
                "tip_error_p95_mm": s["tip_error"]["all"]["p95_mm"],
            }
            for kind in ("pick", "place"):
                if kind in s:
                    row[policy][kind] = {
                        "updates": s[kind]["mean_updates"],
                        "distance_mm": s[kind]["mean_correction_distance_mm"],
                        "timeouts": s[kind]["correction_timeouts"],
                        "settled": s[kind].get("correction_settled", 0),
                        "reapproached": s[kind].get("reapproached", 0),
                    }
            if policy == "ivs" and "uncertainty" in s:
                row[policy]["uncertainty"] = s["uncertainty"]["all"]["confusion"]
        rows.append(row)
    return rows


def signal_line(rows: list[dict]) -> str:
    """The safety signal's precision / recall at predicting a failed subtask, over all rows."""
    cm = [r["ivs"]["uncertainty"] for r in rows if "uncertainty" in r["ivs"]]
    if not cm:
        return "The model carries no safety signal."
    tp, fp, fn = (sum(c[k] for c in cm) for k in ("tp", "fp", "fn"))
    prec = f"{100 * tp / (tp + fp):.0f} %" if tp + fp else "undefined (nothing flagged)"
    rec = f"{100 * tp / (tp + fn):.0f} %" if tp + fn else "undefined (no failures)"
    return (
        f"Safety signal over all IVS corrections: {tp + fp} flagged, {tp + fn} failed subtasks; "
        f"precision {prec}, recall {rec} (tp {tp}, fp {fp}, fn {fn})."
    )


def table(rows: list[dict], args: argparse.Namespace) -> str:
    ok = sum(r["ivs"]["transfer"] >= 0.97 for r in rows)
    picked = (
        f", the {args.n} with the largest UNCAL tip error of {args.hardest_of} "
        f"({args.screen_trials} trials each from seed {args.screen_seed})"
        if args.hardest_of
        else ""
    )
    lines = [
        f"# IVS on {len(rows)} instruments drawn from `{args.distribution}` "
        f"(draw seed {args.draw_seed}{picked}), {args.trials} trials each from seed {args.seed}",
        "",
        f"Model: `{args.model}`. IVS at or above 97 % on {ok} of {len(rows)} instruments.",
        "",
        "Servo: " + ", ".join(f"{k} {v:g}" for k, v in servo_settings(args).items()) + ".",
        "",
        signal_line(rows),
        "",
        "| instrument | drawn as | UNCAL tip error mean / p95 mm | UNCAL transfer | IVS transfer "
        "| IVS updates pick / place | IVS timeouts pick / place | IVS settled pick / place |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["uncal"]["tip_error_mm"]):
        u, v = r["uncal"], r["ivs"]
        upd = " / ".join(f"{v[k]['updates']:.1f}" if k in v else "-" for k in ("pick", "place"))
        tmo = " / ".join(str(v[k]["timeouts"]) if k in v else "-" for k in ("pick", "place"))
        stl = " / ".join(str(v[k].get("settled", 0)) if k in v else "-" for k in ("pick", "place"))
        lines.append(
            f"| {r['instrument']} | {r['drawn_as']} | "
            f"{u['tip_error_mm']:.2f} / {u['tip_error_p95_mm']:.2f} | "
            f"{100 * u['transfer']:.1f} % ({u['transfers']}) | "
            f"{100 * v['transfer']:.1f} % ({v['transfers']}) | {upd} | {tmo} | {stl} |"
        )
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    err = [r["uncal"]["tip_error_mm"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.scatter(err, [100 * r["ivs"]["transfer"] for r in rows], label="IVS (trained on A)")
    ax.scatter(err, [100 * r["uncal"]["transfer"] for r in rows], marker="x", label="UNCAL")
    ax.axhline(97, color="grey", lw=0.8, ls="--", label="97 %")
    ax.set_xlabel("instrument's UNCAL tip error after approach, mean (mm)")
    ax.set_ylabel("transfer success (%)")
    ax.set_ylim(-3, 103)
    ax.set_title("Drawn instruments: success against cable error")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--model", required=True, help="exported IVS ensemble (ONNX)")
    ap.add_argument("--distribution", default="shipped_1to2x", help="name or TOML path")
    ap.add_argument("--n", type=int, default=20, help="instruments to draw")
    ap.add_argument("--draw-seed", type=int, default=61000, help="seed of the draws")
    ap.add_argument("--trials", type=int, default=10, help="trials per instrument and policy")
    ap.add_argument("--seed", type=int, default=62000, help="first trial seed")
    ap.add_argument("--out", type=Path, default=Path("out/generalisation"), help="output folder")
    ap.add_argument("--servo-radius", type=float, default=None, help="servo radius (mm)")
    ap.add_argument("--time-limit", type=float, default=None, help="correction time limit (s)")
    ap.add_argument("--settle", type=float, default=None, help="servo settle window (s, 0: off)")
    ap.add_argument(
        "--reapproach", type=float, default=None, help="servo re-approach gate (mm, 0: off)"
    )
    ap.add_argument(
        "--hardest-of", type=int, default=None, metavar="N",
        help="draw N instruments and keep the n with the largest UNCAL tip error",
    )  # fmt: skip
    ap.add_argument("--screen-trials", type=int, default=3, help="UNCAL trials per screened draw")
    ap.add_argument("--screen-seed", type=int, default=25000, help="first screening trial seed")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args()
    if args.hardest_of is not None and not args.n <= args.hardest_of:
        ap.error(f"--hardest-of {args.hardest_of}: must be at least --n {args.n}")
    if args.n < 1 or args.trials < 1 or args.screen_trials < 1:
        ap.error("--n, --trials and --screen-trials must be at least 1")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = run(args)
    text = table(rows, args)
    (args.out / "generalisation.md").write_text(text)
    (args.out / "generalisation.json").write_text(json.dumps(rows, indent=2))
    plot(rows, args.out / "generalisation.png")
    print(text)


if __name__ == "__main__":
    main()
