"""Vision against truth: the same trials with the coarse planner seeing through the camera.

Registers the simulated camera once (``ivs-deploy register`` on a non-default mount), then runs
``ivs-deploy eval`` for every policy x instrument cell twice on the same seeds: with
``--perception truth`` (the judge's poses plus noise) and with ``--perception vision`` through
that mount and the registration. Writes one JSON per cell into ``--out`` (a cell whose JSON is
there is not run again), the table as JSON (``--json``) and, with ``--doc``, between the
markers of docs/PERCEPTION.md.

    python scripts/vision_vs_truth.py --model out/reproduce/ivs_A_k4.onnx --trials 30 \\
        --seed 63000 --camera mount_right --out out/vision_vs_truth \\
        --json docs/vision_vs_truth.json --doc docs/PERCEPTION.md
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

from deploy.rig.register import RegistrationConfig, register
from deploy.trials.eval import EvalConfig, evaluate
from deploy.vision.registration import load_registration

POLICIES = ("ivs", "uncal")
BEGIN, END = "<!-- vision-vs-truth:begin -->", "<!-- vision-vs-truth:end -->"


def _registration(out: Path, camera: str, seed: int) -> Path:
    path = out / f"registration_{Path(camera).stem}.toml"
    if not path.exists():
        register(RegistrationConfig(backend="sim", out=path, camera=camera, seed=seed))
    return path


def _cell(cfg: EvalConfig, path: Path) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    summary, _ = evaluate(cfg, progress=True)
    summary["cell_wall_s"] = time.perf_counter() - t0
    path.write_text(json.dumps(summary, indent=1, default=str))
    return summary


def _row(policy: str, instrument: str, truth: dict, vision: dict) -> dict:
    def pct(s: dict) -> float:
        return 100.0 * s["transfer_success_rate"]

    def frac(s: dict, kind: str) -> str:
        return f"{s[f'{kind}s_succeeded']}/{s[f'{kind}s_attempted']}"

    return {
        "policy": policy,
        "instrument": instrument,
        "truth_pct": round(pct(truth), 2),
        "vision_pct": round(pct(vision), 2),
        "delta_points": round(pct(vision) - pct(truth), 2),
        "truth": {k: frac(truth, k) for k in ("pick", "place", "transfer")},
        "vision": {k: frac(vision, k) for k in ("pick", "place", "transfer")},
        "truth_failed_seeds": truth.get("failed_seeds", []),
        "vision_failed_seeds": vision.get("failed_seeds", []),
        "wall_s": {"truth": truth.get("cell_wall_s"), "vision": vision.get("cell_wall_s")},
    }


def markdown(rows: list[dict], meta: dict) -> str:
    lines = [
        f"Seeds {meta['seed']}..{meta['seed'] + meta['trials'] - 1} ({meta['trials']} trials "
        f"per cell), camera `{meta['camera']}` registered once (`ivs-deploy register --backend "
        f"sim --sim-camera {meta['camera']}`, sim seed {meta['registration_seed']}); "
        f"model `{meta['model']}` ({(meta['model_digest'] or '')[:19]}).",
        "",
        "| policy | instrument | truth: transfer | vision: transfer | vision - truth | "
        "truth pick / place | vision pick / place |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        t, v = r["truth"], r["vision"]
        lines.append(
            f"| {r['policy'].upper()} | {r['instrument']} | {r['truth_pct']:.1f} % "
            f"({t['transfer']}) | {r['vision_pct']:.1f} % ({v['transfer']}) | "
            f"{r['delta_points']:+.1f} | {t['pick']} / {t['place']} | {v['pick']} / {v['place']} |"
        )
    return "\n".join(lines)


def _write_doc(doc: Path, text: str) -> None:
    body = doc.read_text()
    if BEGIN not in body or END not in body:
        raise SystemExit(f"{doc}: no {BEGIN} ... {END} markers")
    head, rest = body.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    doc.write_text(f"{head}{BEGIN}\n{text}\n{END}{tail}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="IVS ONNX ensemble")
    ap.add_argument("--instruments", default="A,B,C", help="comma-separated profiles")
    ap.add_argument("--policies", default=",".join(POLICIES), help="ivs, uncal")
    ap.add_argument("--trials", type=int, default=30, help="trials per cell")
    ap.add_argument("--seed", type=int, default=63000, help="first trial seed (reporting: 63000+)")
    ap.add_argument("--camera", default="mount_right", help="sim camera profile to register")
    ap.add_argument("--registration-seed", type=int, default=0, help="sim seed of the register run")
    ap.add_argument("--workers", type=int, default=0, help="processes per cell (0 = all cores)")
    ap.add_argument("--out", type=Path, default=Path("out/vision_vs_truth"), help="cell JSONs")
    ap.add_argument("--json", type=Path, default=None, help="write the table as JSON here")
    ap.add_argument("--doc", type=Path, default=None, help="write the table into this Markdown")
    ap.add_argument("--only", choices=["truth", "vision"], default=None, help="run one side")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    reg = None
    if a.only != "truth":
        reg = _registration(a.out, a.camera, a.registration_seed)
        load_registration(reg)  # refuses a bad file before any trial runs
    cells: dict[tuple[str, str, str], dict] = {}
    for policy in a.policies.split(","):
        for inst in a.instruments.split(","):
            for side in ("truth", "vision"):
                if a.only and side != a.only:
                    continue
                cfg = EvalConfig(
                    policy=policy,
                    instrument=inst,
                    trials=a.trials,
                    seed=a.seed,
                    workers=a.workers,
                    model=a.model if policy == "ivs" else None,
                    perception=side,
                    camera=a.camera if side == "vision" else None,
                    registration=str(reg) if side == "vision" else None,
                )
                name = f"{policy}_{inst}_{side}_{a.seed}_{a.trials}.json"
                cells[(policy, inst, side)] = _cell(cfg, a.out / name)
                print(f"{name}: {100 * cells[(policy, inst, side)]['transfer_success_rate']:.1f} %")
    if a.only:
        return
    rows = [
        _row(p, i, cells[(p, i, "truth")], cells[(p, i, "vision")])
        for p in a.policies.split(",")
        for i in a.instruments.split(",")
    ]
    digest = next(
        (
            c["provenance"]["model"]["digest"]
            for c in cells.values()
            if c["provenance"].get("model")
        ),
        None,
    )
    meta = {
        "model": Path(a.model).name,
        "model_digest": digest,
        "trials": a.trials,
        "seed": a.seed,
        "camera": a.camera,
        "registration_seed": a.registration_seed,
        "registration": asdict_safe(load_registration(reg)),
    }
    text = markdown(rows, meta)
    print(text)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    if a.doc:
        _write_doc(a.doc, text)


def asdict_safe(reg) -> dict:
    """The registration's written fields (arrays as lists)."""
    d = asdict(reg)
    d.pop("detail", None)
    return json.loads(json.dumps(d, default=lambda v: v.tolist()))


if __name__ == "__main__":
    main()
