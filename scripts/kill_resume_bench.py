"""SIGKILL the collector at random moments, resume, and check nothing committed was lost or altered.

1. A reference store is recorded without interruption (``ivs-collect sim``, same seed).
2. ``cycles`` times: start ``ivs-collect sim`` on the test store, SIGKILL it after a random delay,
   then open the store with the reader and check that every episode committed before is still
   there with the same digest, that each episode equals the reference's for the same
   (subtask, peg, seed), and note whether the kill left a torn tail.
3. A last run finishes the protocol; ``verify`` (all invariants and data digests) must pass and
   the store must hold exactly the reference's demonstrations.

Prints a JSON report; exits 1 on any violation.

    python scripts/kill_resume_bench.py --cycles 20 --reps 8
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from collect.store import DemoReader, check_store

ROOT = Path(__file__).resolve().parents[1]


def collector(out: Path, a: argparse.Namespace) -> list[str]:
    return [sys.executable, "-m", "collect.cli", "sim", "--out", str(out), "--reps", str(a.reps),
            "--seed", str(a.seed), "--instrument", a.instrument, "--no-progress", "--json", "-"]  # fmt: skip


def episodes(path: Path) -> list[tuple[str, int, int, str]]:
    """(subtask, peg, seed, digest) of every committed episode, in store order."""
    if not path.exists():
        return []
    m = DemoReader(path).meta
    return list(zip(m["subtask"], m["peg"], m["seed"], m["digest"], strict=True))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cycles", type=int, default=20)
    p.add_argument("--reps", type=int, default=8, help="protocol repetitions (x 24 episodes)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--instrument", default="A")
    p.add_argument("--min-delay", type=float, default=0.5, help="s after start before the kill")
    p.add_argument("--max-delay", type=float, default=3.0)
    p.add_argument("--rng", type=int, default=0, help="seed of the kill times")
    p.add_argument("--workdir", default=None, help="default: a temporary directory (removed)")
    a = p.parse_args()
    rng = random.Random(a.rng)
    work = Path(a.workdir or tempfile.mkdtemp(prefix="ivs-kill-"))
    work.mkdir(parents=True, exist_ok=True)
    ref, store = work / "reference", work / "killed"
    for path in (ref, store):
        shutil.rmtree(path, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.monotonic()
    subprocess.run(collector(ref, a), check=True, env=env, stdout=subprocess.DEVNULL, cwd=ROOT)
    reference = {e[:3]: e[3] for e in episodes(ref)}
    ref_s = time.monotonic() - t0
    problems: list[str] = []
    log = []
    before: list[tuple[str, int, int, str]] = []
    for cycle in range(a.cycles):
        child = subprocess.Popen(collector(store, a), env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL, cwd=ROOT)  # fmt: skip
        delay = rng.uniform(a.min_delay, a.max_delay)
        try:
            child.wait(timeout=delay)
            killed = False
        except subprocess.TimeoutExpired:
            os.kill(child.pid, signal.SIGKILL)
            child.wait()
            killed = True
        quick = check_store(store, deep=False) if store.exists() else None
        torn = bool(quick and any("torn" in w or "temporary" in w for w in quick.warnings))
        if quick is not None and not quick.ok:
            problems.append(f"cycle {cycle}: store damaged after the kill: {quick.errors}")
            break
        after = episodes(store)
        if after[: len(before)] != before:
            problems.append(f"cycle {cycle}: committed episodes were lost or altered")
        for e in after:
            if reference.get(e[:3]) != e[3]:
                problems.append(f"cycle {cycle}: episode {e[:3]} differs from the reference")
        log.append({"cycle": cycle, "killed": killed, "delay_s": round(delay, 2),
                    "episodes": len(after), "new": len(after) - len(before), "torn_tail": torn})  # fmt: skip
        before = after
        if not killed:
            break
    final = subprocess.run(collector(store, a), env=env, stdout=subprocess.PIPE, cwd=ROOT)
    report = check_store(store, deep=True)
    final_eps = episodes(store)
    if final.returncode != 0:
        problems.append(f"final run exited {final.returncode}")
    if not report.ok:
        problems.append(f"verify failed: {report.errors}")
    if {e[:3]: e[3] for e in final_eps} != reference or len(final_eps) != len(reference):
        problems.append("final store does not hold exactly the reference demonstrations")
    result = {
        "cycles": len(log),
        "kills": sum(c["killed"] for c in log),
        "kills_with_torn_tail": sum(c["torn_tail"] for c in log),
        "episodes": len(final_eps),
        "reference_episodes": len(reference),
        "verify_ok": report.ok,
        "verify_warnings": report.warnings,
        "problems": problems,
        "reference_s": round(ref_s, 1),
        "total_s": round(time.monotonic() - t0, 1),
        "log": log,
    }
    print(json.dumps(result, indent=2))
    if a.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
