"""Probe the demo-store reader with damaged stores: crashes and silent acceptances must be 0.

Makes a small store of synthetic episodes, then ``--copies`` damaged copies of it, cycling
through every kind of damage in ``tests/collect/store_damage.py`` (seeded: the same arguments
give the same damage). Each copy is checked in its own process twice, by ``ivs-collect verify``
and by a `DemoReader` read of every episode, and counted as

- a crash when a process ends by a signal (a decompressor reading past a buffer: SIGSEGV);
- silently accepted when verify or the reader says it is fine although it was damaged.

Then it measures what checking digests on read costs (`DemoReader(verify_digests=...)`), in ms
per episode of full-size simulator frames (544 x 832).

    python scripts/probe_stores.py [--copies 42] [--seed 0] [--json out.json]

Runs in about a minute on two cores. Frames of 240 x 384 are large enough that an unchecked
truncated chunk makes Blosc read past the end of its buffer.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "collect"))  # the damages are a test helper

from store_damage import DAMAGES  # noqa: E402

from collect.store import DemoReader, DemoWriter  # noqa: E402
from collect.synthetic import (  # noqa: E402
    commit_synthetic_episode,
    store_attrs,
    write_synthetic,
)

VERIFY = [sys.executable, "-m", "collect.cli", "verify"]
READ_ALL = """
import sys
from collect.store import DemoReader, StoreError
try:
    r = DemoReader(sys.argv[1])
    for i in range(len(r)):
        r.episode(i)
except StoreError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(1)
print("ok")
"""
READER = [sys.executable, "-c", READ_ALL]


def _quiet_synthetic(path: Path, episodes: int, height: int, width: int) -> None:
    with contextlib.redirect_stdout(io.StringIO()):  # it prints a line per commit
        write_synthetic(str(path), episodes, height=height, width=width)


def _run(cmd: list[str], store: Path) -> tuple[int, str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    res = subprocess.run(
        [*cmd, str(store)], capture_output=True, text=True, cwd=store.parent, env=env, timeout=300
    )
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error: ")]
    return res.returncode, (lines[0] if lines else res.stderr.strip()[-200:])


def probe(copies: int, seed: int, work: Path, height: int, width: int) -> dict:
    base = work / "base"
    _quiet_synthetic(base, 3, height, width)
    kinds = sorted(DAMAGES)
    crashes, accepted, by_kind = [], [], Counter()
    for n in range(copies):
        kind = kinds[n % len(kinds)]
        store = work / f"copy{n}"
        shutil.copytree(base, store)
        done = DAMAGES[kind](store, np.random.default_rng([seed, n]))
        by_kind[kind] += 1
        for tool, cmd in (("verify", VERIFY), ("reader", READER)):
            rc, said = _run(cmd, store)
            if rc < 0:
                crashes.append(f"{kind} ({done.detail}): {tool} killed by signal {-rc}")
            elif rc == 0:
                accepted.append(f"{kind} ({done.detail}): {tool} said ok")
        shutil.rmtree(store)
    return {
        "stores_corrupted": copies,
        "kinds": dict(by_kind),
        "processes": 2 * copies,
        "crashes": len(crashes),
        "silently_accepted": len(accepted),
        "crash_cases": crashes,
        "accepted_cases": accepted,
    }


def digest_cost(work: Path, episodes: int = 4, height: int = 544, width: int = 832) -> dict:
    """ms per episode to read every episode with and without digest checks (best of 3)."""
    path = work / "full"
    with DemoWriter.open(path, attrs=store_attrs(width, height), durable=False) as w:
        for i in range(episodes):
            commit_synthetic_episode(w, i, height, width)
    frames = int(DemoReader(path).num_frames)
    best = {}
    for verify in (False, True, False, True, False, True):
        r = DemoReader(path, verify_digests=verify)
        t0 = time.perf_counter()
        for i in range(len(r)):
            r.episode(i)
        dt = (time.perf_counter() - t0) * 1e3
        best[verify] = min(best.get(verify, dt), dt)
    return {
        "episodes": episodes,
        "frames": frames,
        "frame": f"{height}x{width}x3 uint8",
        "read_ms_per_episode": round(best[False] / episodes, 2),
        "read_and_verify_ms_per_episode": round(best[True] / episodes, 2),
        "digest_ms_per_episode": round((best[True] - best[False]) / episodes, 2),
        "digest_ms_per_frame": round((best[True] - best[False]) / frames, 3),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--copies", type=int, default=2 * len(DAMAGES), help="damaged stores")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--height", type=int, default=240, help="frame height of the probed store")
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--no-cost", action="store_true", help="skip the digest-cost measurement")
    p.add_argument("--json", default=None, help="also write the result here")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ivs-probe-") as tmp:
        result = probe(a.copies, a.seed, Path(tmp), a.height, a.width)
        if not a.no_cost:
            result["digest_cost"] = digest_cost(Path(tmp))
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    print(
        f"stores corrupted {result['stores_corrupted']} ({len(result['kinds'])} kinds,"
        f" {result['processes']} reader processes): crashes {result['crashes']},"
        f" silently accepted {result['silently_accepted']}"
    )
    for line in result["crash_cases"] + result["accepted_cases"]:
        print(f"  {line}")
    if "digest_cost" in result:
        c = result["digest_cost"]
        print(
            f"digest check on read: {c['digest_ms_per_episode']} ms per episode"
            f" ({c['digest_ms_per_frame']} ms per {c['frame']} frame;"
            f" read {c['read_ms_per_episode']} ms -> {c['read_and_verify_ms_per_episode']} ms)"
        )
    print(f"wall {result['wall_s']} s")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0 if result["crashes"] == result["silently_accepted"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
