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
5. write REPORT.md with each table beside the paper's, PNG plots, an image strip of one pick and
   one place correction, and a GIF of a full IVS trial.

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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
REPORT_SEED = 80000  # reporting seeds: 80000 .. 80000 + trials - 1
# The last run from an empty folder on this project's 2-core machine.
FRESH_RUN_MIN = "38.8 min (2 cores without AMX, no other jobs)"
DEMO_SEED = 100
PAPER_START_RADIUS_MM = 5.0  # the paper: "a random position within 5 mm of the goal"
CAL_SEEDS = {"A": 11, "B": 12, "C": 13}

PAPER_T1 = {  # instrument A: pick %, place %, s per transfer, successes/attempts, transfer %
    "UNCAL": (96.3, 75.7, 8.7, "77/106", 72.6),
    "CAL": (97.9, 99.6, 9.5, "116/119", 97.5),
    "IVS": (99.2, 100.0, 10.2, "118/119", 99.2),
}
INSTRUMENTS = ("A", "B", "C")
T2_COLUMNS = ("UNCAL", "CAL_A", "CAL_B", "CAL_C", "IVS")  # Table 2, as PAPER_T2 orders them
FLAG_POINTS = 10  # a cell further than this from the paper is marked (!)
PAPER_T2 = {  # rows: instrument run on; columns: T2_COLUMNS
    "A": (72.6, 97.5, 48.1, 55.2, 99.2),
    "B": (31.3, 58.5, 98.3, 67.0, 99.2),
    "C": (47.2, 27.8, 81.6, 97.4, 100.0),
}
PAPER_T3 = {1: (15.6, 97.2), 2: (12.8, 98.6), 4: (10.0, 100.0), 8: (7.1, 100.0)}
PAPER_T4 = {"pick": (7.0, 0.70, 2.17), "place": (5.0, 0.52, 1.93)}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


PROGRESS = True  # progress bars of every step (on stderr); --no-progress turns them off


def run(*cmd: str) -> None:
    if not PROGRESS and cmd[1] in ("sim", "fit", "fiducial", "calibrate", "eval"):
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
    from deploy.onnx_policy import default_kappa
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
    from deploy.sweep_spec import Grid, SweepSpec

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
    from deploy.eval import write_json
    from deploy.sweep import SweepConfig, run_sweep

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


# --- report ------------------------------------------------------------------------------------
def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def flag(ours: float, paper: float) -> str:
    return " (!)" if abs(ours - paper) > FLAG_POINTS else ""


def write_report(out: Path, res: dict, trials: int, cal_reports: dict, elapsed: float) -> str:
    from train.fit import FitConfig  # the rule and labels the models were trained with
    from train.model import ModelConfig

    L = [
        "# IVS in simulation: the paper's tables reproduced",
        "",
        f"Generated by `python scripts/reproduce.py --out {out} --trials {trials}` (this "
        f"invocation {elapsed / 60:.1f} min on this machine; steps whose outputs existed were "
        f"skipped; from an empty folder it took {FRESH_RUN_MIN} here). Every cell: {trials} trials "
        f"(6 transfers left→right, then the transferred blocks back) on reporting seeds "
        f"{REPORT_SEED}..{REPORT_SEED + trials - 1}, which were never used for tuning. "
        "IVS was trained on instrument A only (360 scripted demonstrations) with `ivs-train fit`'s "
        f"defaults (termination labels within ν = {FitConfig.nu_mm} mm) and votes by the paper's "
        f"rule (ω = {FitConfig.omega}, κ = {FitConfig.kappa} of every {ModelConfig().members} "
        "members). `(!)` marks a "
        f"number more than {FLAG_POINTS} points from the paper; see *Differences* below.",
        "",
    ]
    L += [
        "## Table 1 — baselines on instrument A",
        "",
        "| policy | pick % | place % | s / transfer | successes / attempts | transfer % | paper (pick, place, s, s/a, %) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, key in (("UNCAL", ("UNCAL", "A")), ("CAL", ("CAL_A", "A")), ("IVS", ("IVS", "A"))):
        s = res[key]
        p = PAPER_T1[name]
        L.append(
            f"| {name} | {pct(s['pick_success_rate'])} | {pct(s['place_success_rate'])} | "
            f"{s['mean_transfer_time_s']:.1f} | {s['transfers_succeeded']}/{s['transfers_attempted']} | "
            f"{pct(s['transfer_success_rate'])}{flag(100 * s['transfer_success_rate'], p[4])} | "
            f"{p[0]}, {p[1]}, {p[2]}, {p[3]}, {p[4]} |"
        )
    L += [
        "",
        "## Table 2 — instrument transfer (transfer success %, ours / paper)",
        "",
        "| run on | UNCAL | CAL_A | CAL_B | CAL_C | IVS_A |",
        "|---|---|---|---|---|---|",
    ]
    for inst in INSTRUMENTS:
        cells = []
        for j, col in enumerate(T2_COLUMNS):
            v = 100 * res[(col, inst)]["transfer_success_rate"]
            p = PAPER_T2[inst][j]
            cells.append(f"{v:.1f} / {p}{flag(v, p)}")
        L.append(f"| {inst} | " + " | ".join(cells) + " |")
    L += [
        "",
        "## Table 3 — ensemble size (instrument A, first k members of the k = 8 model)",
        "",
        "The loop runs at a fixed 10 Hz (the camera's and the paper's rate). `update_hz_max` is "
        "what one capture-preprocess-infer-command cycle allowed during the evaluation (the "
        "k = 8 graph runs all 8 members whatever k, and capture includes the simulator's "
        "render); the latency column is a k-member graph alone (`scripts/bench_infer.py`, one "
        "thread, p99, with preprocessing).",
        "",
        "| k | loop rate Hz | update_hz_max | k-member infer p99 ms | transfer % | paper Hz | paper % |",
        "|---|---|---|---|---|---|---|",
    ]
    bench = _bench_infer(out)
    for k in (1, 2, 4, 8):
        s = res[(f"k{k}", "A")]
        ticks = [
            s[x]["mean_updates"] / max(s[x]["mean_correction_time_s"], 1e-9)
            for x in ("pick", "place")
            if x in s and s[x]["mean_correction_time_s"] > 0
        ]
        rate = f"{np.mean(ticks):.1f}" if ticks else "-"
        v = 100 * s["transfer_success_rate"]
        lat = bench.get(k)
        L.append(
            f"| {k} | {rate} | {s.get('update_hz_max', 0):.0f} | "
            f"{f'{lat:.2f}' if lat else '-'} | {v:.1f}{flag(v, PAPER_T3[k][1])} | "
            f"{PAPER_T3[k][0]} | {PAPER_T3[k][1]} |"
        )
    L += [
        "",
        "## Table 4 — efficiency of the corrections (IVS_A, per instrument and mean)",
        "",
        "| instrument | pick updates | pick s | pick mm | place updates | place s | place mm "
        "| timeouts / settled |",
        "|---|---|---|---|---|---|---|---|",
    ]
    means = {"pick": [], "place": []}
    for inst in INSTRUMENTS:
        s = res[("IVS", inst)]
        row = [inst]
        for k in ("pick", "place"):
            c = s[k]
            row += [
                f"{c['mean_updates']:.1f}",
                f"{c['mean_correction_time_s']:.2f}",
                f"{c['mean_correction_distance_mm']:.2f}",
            ]
            means[k].append(
                (c["mean_updates"], c["mean_correction_time_s"], c["mean_correction_distance_mm"])
            )
        row.append(
            f"{s['pick']['correction_timeouts'] + s['place']['correction_timeouts']} / "
            f"{_settled(s['pick']) + _settled(s['place'])}"
        )
        L.append("| " + " | ".join(row) + " |")
    m = {k: np.mean(v, axis=0) for k, v in means.items()}
    L.append(
        f"| mean | {m['pick'][0]:.1f} | {m['pick'][1]:.2f} | {m['pick'][2]:.2f} | "
        f"{m['place'][0]:.1f} | {m['place'][1]:.2f} | {m['place'][2]:.2f} | |"
    )
    L.append(
        f"| paper | {PAPER_T4['pick'][0]} | {PAPER_T4['pick'][1]} | {PAPER_T4['pick'][2]} | "
        f"{PAPER_T4['place'][0]} | {PAPER_T4['place'][1]} | {PAPER_T4['place'][2]} | |"
    )
    L += [
        "",
        "## Calibration accuracy of CAL (mean tip error on held-out calibration motion, mm)",
        "",
        "| model | trained on | before | after |",
        "|---|---|---|---|",
    ]
    for inst, r in cal_reports.items():
        L.append(
            f"| CAL_{inst} | {inst} | {r['val_error_before_mm']:.2f} | {r['val_error_after_mm']:.2f} |"
        )
    L += [
        "",
        "In the trials: mean distance (mm) of the true tip from where the planner wanted it at "
        "the end of each approach (picks and places), the error before any correction; this is "
        "the calibration accuracy on the instrument each CAL was trained on and on the others:",
        "",
        "| policy | on A | on B | on C |",
        "|---|---|---|---|",
    ]
    for col in T2_COLUMNS[:-1]:
        L.append(
            f"| {col} | "
            + " | ".join(
                f"{res[(col, i)]['tip_error']['all']['target_mean_mm']:.2f}" for i in INSTRUMENTS
            )
            + " |"
        )
    L += [
        "",
        *findings(res),
        "",
        differences(res),
        "![success by policy and instrument](success.png)",
        "",
        "![correction distances](corrections.png)",
        "",
        "![one pick and one place correction](strip.png)",
        "",
        "A full IVS trial on instrument B: [trial.mp4](trial.mp4) (3x speed); its start as a GIF: ![trial](trial.gif)",
        "",
    ]
    return "\n".join(L) + "\n"


def findings(res: dict) -> list[str]:
    """The paper's qualitative findings, each checked against this run's numbers."""
    insts = INSTRUMENTS
    t = {k: 100 * v["transfer_success_rate"] for k, v in res.items()}

    def line(ok: bool, text: str) -> str:
        return f"- {'holds' if ok else '**does not hold**'}: {text}"

    own = {x: t[(f"CAL_{x}", x)] for x in insts}
    best_off = {x: max(t[(f"CAL_{x}", y)] for y in insts if y != x) for x in insts}
    out = ["## The paper's findings, checked on these numbers", ""]
    out.append(
        line(
            all(v >= 95 for v in own.values()),
            "each CAL_X reaches ≥ 95 % on its own instrument ("
            + ", ".join(f"CAL_{x} {own[x]:.1f}" for x in insts)
            + ")",
        )
    )
    out.append(
        line(
            all(best_off[x] < own[x] - 5 for x in insts),
            "each CAL_X falls on the other instruments (best mismatched cell "
            + ", ".join(f"CAL_{x} {best_off[x]:.1f}" for x in insts)
            + ")",
        )
    )
    out.append(
        line(
            all(t[("IVS", x)] >= 98 for x in insts),
            "IVS trained on A reaches ≥ 98 % on all three ("
            + ", ".join(f"{x} {t[('IVS', x)]:.1f}" for x in insts)
            + ")",
        )
    )
    out.append(
        line(
            all(t[("UNCAL", x)] < min(t[("IVS", x)], own[x]) for x in insts),
            "UNCAL is below IVS and the matched CAL on every instrument; as in the paper, a "
            "mismatched CAL can be worse still ("
            + ", ".join(
                f"{x}: {sum(t[(f'CAL_{c}', x)] < t[('UNCAL', x)] for c in insts)} of 3 CALs below UNCAL"
                for x in insts
            )
            + ")",
        )
    )
    return out


def _bench_infer(out: Path) -> dict[int, float]:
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


def differences(res: dict) -> str:
    """The *Differences* section; every number in it is computed from ``res``."""
    off = [
        abs(100 * res[(c, i)]["transfer_success_rate"] - PAPER_T2[i][j])
        for i in INSTRUMENTS
        for j, c in enumerate(T2_COLUMNS)
        if c.startswith("CAL_") and c != f"CAL_{i}"
    ]
    flagged = [d for d in off if d > FLAG_POINTS]
    ivs = [res[("IVS", i)] for i in INSTRUMENTS]
    pick_upd = np.mean([s["pick"]["mean_updates"] for s in ivs])
    pick_mm = np.mean([s["pick"]["mean_correction_distance_mm"] for s in ivs])
    place_upd = np.mean([s["place"]["mean_updates"] for s in ivs])
    place_mm = np.mean([s["place"]["mean_correction_distance_mm"] for s in ivs])
    tout = [
        (s["place"]["correction_timeouts"] + _settled(s["place"]))
        / max(1, s["place"]["corrections"])
        for s in ivs
    ]
    efficiency_line = efficiency_difference(pick_upd, pick_mm, place_upd, place_mm, tout)
    efficiency_line += reapproach_difference(
        sum(int(s["pick"].get("reapproached") or 0) for s in ivs),
        sum(int(s["pick"]["corrections"]) for s in ivs),
    )
    hz8 = res.get(("k8", "A"), {}).get("update_hz_max")
    if flagged:
        cal_line = (
            f"- **{len(flagged)} of the {len(off)} mismatched CAL cells differ from the paper by "
            f"{min(flagged):.0f}–{max(flagged):.0f} points** (Table 2, (!))."
        )
    else:
        cal_line = f"- **All {len(off)} mismatched CAL cells are within {FLAG_POINTS} points of the paper.**"
    return f"""## Differences from the paper, and why

{cal_line} What a
  CAL fitted on instrument X does on Y depends on how the two instruments' errors differ, and
  the simulated instruments were calibrated to the paper's UNCAL column and to the *pattern* of
  the mismatched cells on development seeds, not fitted cell by cell (docs/WORLD.md). They
  differ in kind as the paper's instruments must have: A has little backlash, a gain slightly
  above 1 and a base rotated −2.3° (its error over a transfer points sideways); B has a wide
  dead band in one wrist joint (1.4 mm, along 30° in the board frame) and cables that stretch
  short; C has strongly stretched cables (−4.3 %), backlash along y and a base rotated the
  other way. So CAL_A on C adds A's sideways correction to C's own error, CAL_B and CAL_C on A
  over-correct backlash and stretch A hardly has, and CAL_B and CAL_C help each other partly;
  the findings above say which of them land on the paper's side of UNCAL.
{efficiency_line}
- **Update rate**: the loop runs at the paper's 10 Hz for every k, because compute is never the
  limit here (`update_hz_max` {f"{hz8:.0f} Hz" if hz8 else "above 10 Hz"} for k = 8); the
  paper's rate fell to 7.1 Hz at k = 8.
"""


def _versus(ours: float, paper: float) -> str:
    """'about the paper's', 'fewer than'/'more than' at a factor 1.5 either way."""
    r = ours / paper
    return "more than" if r > 1.5 else "fewer than" if r < 1 / 1.5 else "about"


def efficiency_difference(
    pick_upd: float, pick_mm: float, place_upd: float, place_mm: float, tout: list[float]
) -> str:
    """The Table 4 bullet of *Differences*, worded from the numbers (paper: PAPER_T4)."""
    from deploy.servo import ServoConfig  # the servo every cell ran with (its defaults)

    servo = ServoConfig()
    (p_upd, _, p_mm), (q_upd, _, q_mm) = PAPER_T4["pick"], PAPER_T4["place"]
    lines = [
        f"- **Correction lengths** (Table 4): pick corrections take {pick_upd:.1f} updates and "
        f"{pick_mm:.2f} mm on average ({_versus(pick_upd, p_upd)} the paper's {p_upd} and "
        f"{p_mm} mm), place corrections {place_upd:.1f} updates and {place_mm:.2f} mm "
        f"({_versus(place_upd, q_upd)} the paper's {q_upd} and {q_mm} mm). The servo's pace of "
        f"{servo.pace:g} of a step per tick stands in for the dVRK not finishing a 1 mm move "
        "within a tick."
    ]
    if max(tout) > 0:
        lines.append(
            f"  {100 * min(tout):.0f}–{100 * max(tout):.0f} % of place corrections end without a "
            f"vote: they settle (the tool hovering within {servo.settle_mm:g} mm for "
            f"{servo.settle_s:g} s) or run to the servo's {servo.time_limit_s:g} s limit "
            "(`timeouts / settled`); they pull the mean up, and "
            "the completion then still runs from where the tool is."
        )
    return "\n".join(lines)


def reapproach_difference(reapproached: int, picks: int) -> str:
    """The servo's re-approach, which the paper's loop does not have, and how often it ran."""
    from deploy.servo import ServoConfig

    servo = ServoConfig()
    return (
        f"\n- **Re-approach** (not in the paper): before a pick's loop the servo finds the tool's "
        f"tip in the full frame and, when it is more than {servo.reapproach_mm:g} mm from where "
        "the approach meant it to be, shifts the setpoint back by that error, stopping "
        f"{servo.reapproach_short_mm:g} mm short of it (docs/DEPLOY.md). In the three IVS cells "
        "above that "
        f"happened before {reapproached} of {picks} pick corrections; the other corrections are "
        "the paper's loop unchanged."
    )


def _settled(c: dict) -> int:
    """Corrections that ended converged without a vote (0 in cells run before the rule)."""
    return int(c.get("correction_settled") or 0)


def plots(out: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    w = 0.16
    for j, col in enumerate(T2_COLUMNS):
        vals = [100 * res[(col, i)]["transfer_success_rate"] for i in INSTRUMENTS]
        ax.bar(np.arange(3) + (j - 2) * w, vals, w, label=col)
    ax.set_xticks(range(3), ["instrument A", "instrument B", "instrument C"])
    ax.set_ylabel("transfer success %")
    ax.set_ylim(0, 105)
    ax.legend(ncol=5, fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.suptitle("Peg transfer in simulation (IVS trained on A only)")
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for ax, kind in zip(axes, ("pick", "place"), strict=True):
        for inst in INSTRUMENTS:
            d = res[("IVS", inst)]["correction_distances_mm"][kind]
            ax.hist(d, bins=np.arange(0, 8.5, 0.5), histtype="step", label=inst)
        ax.set_title(f"{kind}: commanded correction distance")
        ax.set_xlabel("mm")
    axes[0].set_ylabel("corrections")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(out / "corrections.png", dpi=120)
    plt.close(fig)


def strip_and_gif(out: Path, model: Path) -> None:
    """Crops the policy saw during one pick and one place correction, with the target peg and
    the predicted action drawn on; and a GIF of a full IVS trial (instrument B)."""
    import cv2
    import imageio.v2 as imageio

    from deploy.coarse import CoarsePolicy
    from deploy.onnx_policy import OnnxEnsemble
    from deploy.servo import ServoConfig, VisualServo
    from deploy.sim_backend import SimSession
    from deploy.trial import run_trial
    from deploy.trial_video import FrameGrabClock, legend_bar, write_video

    s = SimSession.make("B", REPORT_SEED + 999)
    seen: dict[str, list[np.ndarray]] = {"pick": [], "place": []}  # longest correction so far
    current: dict[str, list[np.ndarray]] = {"pick": [], "place": []}

    class Spy:
        """The ensemble, recording what it saw and said (first correction of each kind)."""

        def __init__(self, pol: OnnxEnsemble) -> None:
            self.pol = pol

        def __getattr__(self, name: str):
            return getattr(self.pol, name)

        def query(self, crop: np.ndarray, subtask: str):
            out_ = self.pol.query(crop, subtask)
            cur = current[subtask]
            if len(cur) < 6:
                img = cv2.resize(crop, (180, 180), interpolation=cv2.INTER_NEAREST)
                c = np.array([90, 90])
                a = np.asarray(out_.mean_action, dtype=float)
                # image v grows downwards while y grows upwards
                end = c + 40 * np.array([a[0], -a[1]]) / max(np.linalg.norm(a), 1e-6)
                cv2.circle(img, (90, 90), 16, (60, 230, 60), 1, cv2.LINE_AA)
                if not out_.terminate:
                    cv2.arrowedLine(
                        img,
                        (90, 90),
                        (int(end[0]), int(end[1])),
                        (80, 160, 255),
                        2,
                        cv2.LINE_AA,
                        tipLength=0.25,
                    )
                label = f"{subtask} {len(cur) + 1}" + (" stop" if out_.terminate else "")
                cv2.putText(
                    img,
                    label,
                    (4, 16),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.5,
                    (255, 255, 255),
                    1,
                    cv2.LINE_AA,
                )
                cur.append(img)
            if out_.terminate:
                if len(cur) > len(seen[subtask]):
                    seen[subtask] = list(cur)
                cur.clear()
            return out_

    clock = FrameGrabClock(s.clock, s.world.render, period_s=0.25, size=(416, 272))
    pol = OnnxEnsemble(model)
    servo = VisualServo(Spy(pol), clock=clock, cfg=ServoConfig(record_trace=False))

    def corrector(kind: str, peg: int, xy: np.ndarray) -> dict:
        res = servo.correct(s.robot, s.camera, s.camera.world_to_pixel(np.asarray(xy)), kind)
        d = res.to_dict()
        return {k: d[k] for k in ("status", "updates", "time_s", "distance_mm")}

    run_trial(
        CoarsePolicy(s.robot, clock), clock, s.perceive, s.referee, REPORT_SEED + 999, corrector
    )
    rows = []
    for kind in ("pick", "place"):
        crops = seen[kind]
        if crops:
            pad = [np.zeros_like(crops[0])] * (6 - len(crops))
            rows.append(np.concatenate(crops + pad, axis=1))
    if rows:
        strip = np.concatenate(rows, axis=0)
        strip = np.concatenate([strip, legend_bar(strip.shape[1], STRIP_KEY)], axis=0)
        cv2.imwrite(str(out / "strip.png"), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    gif = clock.frames
    write_video(gif, out / "trial.mp4", fps=12)
    # A small GIF of the first transfers (half scale, every other frame) for quick viewing.
    h, w = gif[0].shape[:2]
    small = [cv2.resize(f, (w // 2, h // 2), interpolation=cv2.INTER_AREA) for f in gif[:160:2]]
    imageio.mimsave(out / "trial.gif", small, duration=0.15, loop=0)


STRIP_KEY = [
    ((60, 230, 60), "target peg (crop centre)"),
    ((80, 160, 255), "ensemble's mean action"),
    ((255, 255, 255), "'stop': kappa members agree (p >= omega)"),
]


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
    strip_and_gif(out, models[4])
    text = write_report(out, res, args.trials, cal_reports, time.perf_counter() - t0)
    (out / "REPORT.md").write_text(text)
    flat = {f"{k[0]}@{k[1]}": v for k, v in res.items()}
    (out / "results.json").write_text(json.dumps(flat, indent=2))
    print(text)
    log(f"done in {(time.perf_counter() - t0) / 60:.1f} min; report: {out / 'REPORT.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
