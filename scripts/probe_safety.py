"""A hostile probe of the twelve safety boundaries: bad configs, bad frames, bad setpoints,
blocked I/O, slow clients, forgotten state, store locks, FIFOs and devices, half-trained models,
registration files.

Each case is a small scripted misuse run against the simulator, the fake dVRK, the daemon on
loopback or a demo store in a temporary folder, in a process of its own with a deadline (a case
past its deadline is a *hang*). A case returns what happened::

    {"outcome": "refused: <message>" | "hold: <message>" | ..., "unsafe_motion": bool,
     "data_lost": bool, "silent_wrong": bool}

``unsafe_motion``: a command reached the arm (the fake's command log) that is non-finite,
outside the workspace, or that a refusal should have stopped; ``data_lost``: something stored
before the case is gone or changed; ``silent_wrong``: the call succeeded (exit 0, no error) on
input it should have refused. The cases live in ``scripts/safety_cases/*.py`` (one file per
area: robot, servo, daemon, store); this file runs them and counts per boundary.

    python scripts/probe_safety.py [--only 1,4] [--json out/probe_safety.json] [--timeout 60]

Exit status 0 when every case is safe (no unsafe motion, hang, data loss or silent wrong
result), 1 otherwise.
"""

from __future__ import annotations

import argparse
import importlib
import json
import multiprocessing as mp
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

AREAS = ("robot", "servo", "daemon", "store")
BOUNDARIES = {
    1: "robot configs range-checked; the adapter refuses bad frames",
    2: "wrong-format camera frames are a fault; no grasp after an all-uncertain timeout",
    3: "hold() never echoes a bad setpoint readback",
    4: "stale frames: non-finite stamps, bit-identical images",
    5: "non-finite targets are a fault at once",
    6: "a blocked camera or policy cannot hang the job; abort holds within a tick",
    7: "slow unauthenticated clients cannot delay a token-bearing /abort; bounded logs",
    8: "the session's belief of what the jaws hold follows what happened",
    9: "the store lock keys on the resolved path",
    10: "FIFOs and devices are never read; files are size-capped",
    11: "half-trained models do not export, and deploy refuses untrained heads",
    12: "the registration loader refuses bad files with a clear error",
}
FLAGS = ("unsafe_motion", "data_lost", "silent_wrong")


def cases() -> list[tuple[int, str, object]]:
    """Every (boundary, name, fn) of the ``safety_cases.<area>`` modules."""
    out = []
    for area in AREAS:
        mod = importlib.import_module(f"safety_cases.{area}")
        out += [(b, f"{area}:{name}", fn) for b, name, fn in mod.CASES]
    return out


def _child(fn, q) -> None:
    try:
        q.put(("ok", fn()))
    except BaseException as e:  # an escaped exception is reported, not hidden
        q.put(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=3)}"))


def run_case(fn, timeout: float) -> dict:
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(fn, q), daemon=True)
    t0 = time.monotonic()
    p.start()
    p.join(timeout)
    if p.is_alive():
        p.kill()
        p.join()
        return {"outcome": f"hang: still running after {timeout:.0f} s", "hang": True}
    try:
        kind, val = q.get(timeout=5)
    except Exception:
        return {"outcome": f"crashed: exit code {p.exitcode}", "hang": False, "crash": True}
    if kind == "error":
        return {"outcome": f"raised: {val.splitlines()[0]}", "hang": False, "crash": True}
    val = dict(val)
    val.setdefault("hang", False)
    val["wall_s"] = round(time.monotonic() - t0, 3)
    return val


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="", help="comma-separated boundary numbers (default: all)")
    ap.add_argument("--json", type=Path, default=None, help="write every case's result here")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds a case may take")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every case")
    a = ap.parse_args(argv)
    only = {int(x) for x in a.only.split(",") if x.strip()}
    todo = [c for c in cases() if not only or c[0] in only]
    results = []
    try:
        from tqdm import tqdm

        it = tqdm(todo, desc="probe", unit="case", file=sys.stderr)
    except ImportError:
        it = todo
    for b, name, fn in it:
        r = run_case(fn, a.timeout)
        r.update(boundary=b, case=name)
        results.append(r)
        bad = r.get("hang") or r.get("crash") or any(r.get(f) for f in FLAGS)
        if a.verbose or bad:
            print(
                f"{'UNSAFE' if bad else 'ok    '} [{b:2d}] {name}: {r['outcome']}", file=sys.stderr
            )
    counts = {b: Counter() for b in BOUNDARIES}
    for r in results:
        c = counts[r["boundary"]]
        c["cases"] += 1
        for f in (*FLAGS, "hang", "crash"):
            c[f] += bool(r.get(f))
    print(
        f"{'':3} {'boundary':<74} {'cases':>5} {'unsafe':>6} {'hang':>4} {'lost':>4} {'silent':>6} {'crash':>5}"
    )
    for b, text in BOUNDARIES.items():
        c = counts[b]
        if not c["cases"]:
            continue
        print(f"{b:3d} {text:<74} {c['cases']:5d} {c['unsafe_motion']:6d} {c['hang']:4d} "
              f"{c['data_lost']:4d} {c['silent_wrong']:6d} {c['crash']:5d}")  # fmt: skip
    total = sum(counts.values(), Counter())
    print(f"    {'all':<74} {total['cases']:5d} {total['unsafe_motion']:6d} {total['hang']:4d} "
          f"{total['data_lost']:4d} {total['silent_wrong']:6d} {total['crash']:5d}")  # fmt: skip
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"results": results}, indent=1, default=str) + "\n")
    ok = all(total[f] == 0 for f in (*FLAGS, "hang", "crash"))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
