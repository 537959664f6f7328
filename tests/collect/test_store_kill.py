"""SIGKILL a writing process at random moments and resume: nothing committed is lost or altered.

``scripts/kill_resume_bench.py`` runs the same check for 20 cycles on the real collector.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from collect.store import DemoReader, check_store
from collect.synthetic import synthetic_episode

H, W = 48, 64
TARGET = 14


def _spawn(path: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "collect.synthetic", str(path), "--episodes", str(TARGET)]
    cmd += ["--height", str(H), "--width", str(W)]
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[2]
    )


def _committed_lines(out: str) -> list[int]:
    return [int(line.split()[1]) for line in out.splitlines() if line.startswith("committed ")]


def test_sigkill_and_resume(tmp_path: Path) -> None:
    rng = random.Random(1234)
    path = tmp_path / "demos"
    acknowledged: set[int] = set()
    kills = 0
    for _cycle in range(4):
        child = _spawn(path)
        first = child.stdout.readline()  # wait for the first commit: imports are done
        if first:
            acknowledged.update(_committed_lines(first))
        time.sleep(rng.uniform(0.0, 0.25))
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            kills += 1
        out, _ = child.communicate()
        acknowledged.update(_committed_lines(out))
        # Everything the writer said it committed is there, unaltered.
        r = DemoReader(path)
        assert acknowledged <= set(range(len(r)))
        for i in range(len(r)):
            meta, frames = synthetic_episode(i, H, W)
            ep = r.episode(i)
            assert ep.meta["seed"] == meta["seed"] and ep.num_frames == len(frames)
            np.testing.assert_array_equal(ep.data["rgb"], np.stack([f["rgb"] for f in frames]))
    child = _spawn(path)
    out, _ = child.communicate(timeout=60)
    assert child.returncode == 0
    assert kills >= 2
    report = check_store(path)
    assert report.ok and not report.warnings, (report.errors, report.warnings)
    assert report.num_episodes == TARGET


def test_sigkill_the_sim_collector_and_resume(tmp_path: Path) -> None:
    """The real collector, killed once mid-session: the resumed store equals an uninterrupted one."""
    from collect.protocol import ProtocolConfig
    from collect.record import SimRecordConfig, record_sim

    proto = ProtocolConfig(reps=1, pegs=(0, 1, 6), seed=3)
    ref = tmp_path / "ref"
    record_sim(SimRecordConfig(out=ref, protocol=proto, progress=False))
    path = tmp_path / "killed"
    cmd = [sys.executable, "-m", "collect.cli", "sim", "--out", str(path), "--reps", "1",
           "--pegs", "0,1,6", "--seed", "3", "--no-progress"]  # fmt: skip
    child = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and child.poll() is None:
        ends = path / "meta" / "episode_ends" / ".zarray"
        if ends.exists() and json.loads(ends.read_text())["shape"][0] >= 2:
            break  # two episodes committed: kill it in the middle of the third
        time.sleep(0.02)
    time.sleep(0.1)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert len(DemoReader(path)) >= 2
    record_sim(SimRecordConfig(out=path, protocol=proto, progress=False))
    digests = [DemoReader(p).meta["digest"] for p in (ref, path)]
    assert digests[0] == digests[1] and len(digests[0]) == 6
    assert check_store(path).ok
